"""Waymo perception v2 Parquet folders -> :class:`WaymoLog`.

Layout ``ROOT/<component_tag>/<segment_context_name>.parquet``. ``vehicle_pose`` is required
(the ego track); every other component is optional and its absence disables only what needs
it: ``camera_image`` + ``camera_calibration`` (FRONT images and calibration), ``lidar_box``
(agents), ``stats`` (location and time-of-day tags). Value columns are found by their
``[Component].field.path`` suffix; camera keys may be int8 or strings; transforms float32 or
float64. The vehicle frame is treated as in the v1 Frame (origin at the rear axle).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mdnex.converters.waymo import mapping as M
from mdnex.converters.waymo.log import AGENT_VALUES, CameraFrame, WaymoLog, agents_frame, ego_track, waymo_vehicle
from mdnex.converters.waymo.perception import POSE_TIME_OFFSET_US
from mdnex.errors import MdnexError
from mdnex.format.records import CameraCalibration
from mdnex.geometry.se2 import wrap_angle

COMPONENTS = ("vehicle_pose", "camera_image", "camera_calibration", "lidar_box", "stats")
KEY_SEGMENT = "key.segment_context_name"
KEY_TIME = "key.frame_timestamp_micros"
KEY_CAMERA = "key.camera_name"
KEY_OBJECT = "key.laser_object_id"
FRONT_NAMES = (1, "FRONT", "1")
_OPTICAL_TO_WAYMO_CAMERA = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)


def is_v2_root(path: Path) -> bool:
    """Whether ``path`` holds a ``vehicle_pose`` folder with Parquet files."""
    d = Path(path) / "vehicle_pose"
    return d.is_dir() and any(d.glob("*.parquet"))


def v2_segments(root: Path) -> list[str]:
    """Segment names that have a vehicle_pose file."""
    return sorted(p.stem for p in (Path(root) / "vehicle_pose").glob("*.parquet"))


def component_path(root: Path, component: str, segment: str) -> Path:
    return Path(root) / component / f"{segment}.parquet"


def _column(schema: pa.Schema, suffix: str, path: Path) -> str:
    for name in schema.names:
        if name == suffix or name.endswith("]." + suffix):
            return name
    raise MdnexError(path, f"no column ending in {suffix!r}")


def _read(path: Path, suffixes: list[str], keys: list[str], filters=None,
          optional: tuple[str, ...] = ()) -> tuple[pa.Table, dict]:
    """Read the key columns and the value columns found by suffix; returns (table, suffix -> name).

    Suffixes in ``optional`` may be absent (left out of the mapping).
    """
    try:
        schema = pq.read_schema(path)
        names = {}
        for s in suffixes:
            try:
                names[s] = _column(schema, s, path)
            except MdnexError:
                if s not in optional:
                    raise
        for k in keys:
            if k not in schema.names:
                raise MdnexError(path, f"missing key column {k!r}")
        table = pq.read_table(path, columns=keys + list(names.values()), filters=filters)
    except MdnexError:
        raise
    except (OSError, pa.ArrowException) as e:
        reason = " ".join(str(e).split())[:200]
        raise MdnexError(path, f"unreadable Parquet file ({type(e).__name__}: {reason})") from None
    return table, names


def _matrices(col: pa.ChunkedArray, path: Path) -> np.ndarray:
    """(N, 4, 4) float64 from a (fixed-size) list column of 16 values."""
    arr = col.combine_chunks()
    flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    if len(flat) != 16 * len(arr):
        raise MdnexError(path, f"transform column holds {len(flat)} values for {len(arr)} rows, expected 16 each")
    return flat.reshape(-1, 4, 4)


def read_vehicle_pose(root: Path, segment: str) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps_us (N,), world_from_vehicle (N, 4, 4)) sorted by time."""
    path = component_path(root, "vehicle_pose", segment)
    table, names = _read(path, ["world_from_vehicle.transform"], [KEY_TIME])
    t = table.column(KEY_TIME).to_numpy().astype(np.int64) + POSE_TIME_OFFSET_US
    m = _matrices(table.column(names["world_from_vehicle.transform"]), path)
    order = np.argsort(t, kind="stable")
    t, m = t[order], m[order]
    if np.any(np.diff(t) <= 0):
        raise MdnexError(path, "duplicate frame timestamps")
    if not np.isfinite(m).all():
        raise MdnexError(path, "non-finite vehicle poses")
    return t, m


def _front_filter(path: Path):
    typ = pq.read_schema(path).field(KEY_CAMERA).type
    return [(KEY_CAMERA, "=", "FRONT" if pa.types.is_string(typ) or pa.types.is_large_string(typ) else 1)]


def read_front_images(root: Path, segment: str) -> list[CameraFrame]:
    path = component_path(root, "camera_image", segment)
    table, names = _read(path, ["image", "pose_timestamp"], [KEY_TIME, KEY_CAMERA], _front_filter(path))
    t_frame = table.column(KEY_TIME).to_numpy()
    pose_t = table.column(names["pose_timestamp"]).to_numpy(zero_copy_only=False)
    images = table.column(names["image"]).to_pylist()
    return [CameraFrame(int(round(pt * 1e6)) if pt and pt > 0 else int(tf) + POSE_TIME_OFFSET_US, bytes(img), str(path))
            for tf, pt, img in zip(t_frame, pose_t, images) if img]


def read_front_calibration(root: Path, segment: str) -> CameraCalibration:
    path = component_path(root, "camera_calibration", segment)
    fields = [f"intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")]
    table, names = _read(path, fields + ["extrinsic.transform", "width", "height"], [KEY_CAMERA],
                         _front_filter(path))
    if table.num_rows == 0:
        raise MdnexError(path, "no FRONT camera calibration")
    row = {s: table.column(n)[0].as_py() for s, n in names.items() if s != "extrinsic.transform"}
    ext = _matrices(table.column(names["extrinsic.transform"]).slice(0, 1), path)[0]
    return CameraCalibration(
        name="FRONT", fx=row["intrinsic.f_u"], fy=row["intrinsic.f_v"], cx=row["intrinsic.c_u"],
        cy=row["intrinsic.c_v"], width_px=int(row["width"]), height_px=int(row["height"]),
        ego_from_camera=tuple(float(v) for v in (ext @ _OPTICAL_TO_WAYMO_CAMERA).ravel()),
        distortion=tuple(float(row[f]) for f in fields[4:]))


def read_lidar_boxes(root: Path, segment: str, t_src: np.ndarray, poses: np.ndarray):
    """Boxes moved to the world frame as (ids, classes, values (K, T), valid (K, T))."""
    path = component_path(root, "lidar_box", segment)
    sfx = ["box.center.x", "box.center.y", "box.center.z", "box.size.x", "box.size.y", "box.size.z",
           "box.heading", "type", "speed.x", "speed.y"]
    table, names = _read(path, sfx, [KEY_TIME, KEY_OBJECT], optional=("speed.x", "speed.y"))
    col = {s: table.column(n).to_numpy(zero_copy_only=False) for s, n in names.items()}
    for s in ("speed.x", "speed.y"):
        col.setdefault(s, np.zeros(table.num_rows))
    t = table.column(KEY_TIME).to_numpy().astype(np.int64) + POSE_TIME_OFFSET_US
    ti = np.searchsorted(t_src, t)
    ok = (ti < len(t_src)) & (t_src[np.clip(ti, 0, len(t_src) - 1)] == t)
    ti = ti[ok]
    obj = np.asarray(table.column(KEY_OBJECT).to_pylist(), dtype=object)[ok]
    col = {s: np.asarray(v)[ok] for s, v in col.items()}
    m = poses[ti]
    p = np.einsum("nij,nj->ni", m[:, :3, :3], np.column_stack([col["box.center.x"], col["box.center.y"],
                                                               col["box.center.z"]])) + m[:, :3, 3]
    v = np.einsum("nij,nj->ni", m[:, :2, :2], np.column_stack([np.nan_to_num(col["speed.x"].astype(float)),
                                                               np.nan_to_num(col["speed.y"].astype(float))]))
    yaw = wrap_angle(col["box.heading"].astype(float) + np.arctan2(m[:, 1, 0], m[:, 0, 0]))
    ids, k = np.unique(obj.astype(str), return_inverse=True)
    T = len(t_src)
    src = {"x_m": p[:, 0], "y_m": p[:, 1], "z_m": p[:, 2], "yaw_rad": yaw, "length_m": col["box.size.x"],
           "width_m": col["box.size.y"], "height_m": col["box.size.z"], "vx_mps": v[:, 0], "vy_mps": v[:, 1]}
    values = {}
    for name in AGENT_VALUES:
        arr = np.full((len(ids), T), np.nan)
        arr[k, ti] = np.asarray(src[name], float)
        values[name] = arr
    valid = np.zeros((len(ids), T), bool)
    valid[k, ti] = True
    types = np.zeros(len(ids), int)
    types[k] = col["type"].astype(int)
    classes = [M.LABEL_CLASSES.get(int(c), ("other", f"TYPE_{int(c)}")) for c in types]
    return list(ids), classes, values, valid


def read_stats(root: Path, segment: str) -> dict:
    path = component_path(root, "stats", segment)
    table, names = _read(path, ["time_of_day", "location", "weather"], [])
    if table.num_rows == 0:
        return {}
    return {s: table.column(n)[0].as_py() for s, n in names.items()}


def v2_segment_to_log(root: Path, segment: str) -> WaymoLog:
    """Decode one v2 segment; optional components missing or unreadable are listed in the lineage."""
    root = Path(root)
    t_src, poses = read_vehicle_pose(root, segment)
    used, missing, failed = ["vehicle_pose"], [], {}

    def optional(component: str, fn, default):
        if not component_path(root, component, segment).exists():
            missing.append(component)
            return default
        try:
            out = fn()
        except MdnexError as e:
            failed[component] = str(e)
            return default
        used.append(component)
        return out

    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    grid, ex, ey, ez, eyaw, einterp = ego_track(t_src, poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3], yaw,
                                                np.ones(len(t_src), bool), 0.0, f"{root}: segment {segment}")
    cams = optional("camera_image", lambda: read_front_images(root, segment), [])
    cal = optional("camera_calibration", lambda: read_front_calibration(root, segment), None) if cams else None
    boxes = optional("lidar_box", lambda: read_lidar_boxes(root, segment, t_src, poses), None)
    stats = optional("stats", lambda: read_stats(root, segment), {})
    if boxes is not None:
        agents = agents_frame(boxes[0], boxes[1], t_src, grid, boxes[2], boxes[3])
    else:
        agents = agents_frame([], [], t_src, grid, {k: np.zeros((0, len(t_src))) for k in AGENT_VALUES},
                              np.zeros((0, len(t_src)), bool))
    present = sorted(p.name for p in root.iterdir() if (p / f"{segment}.parquet").exists())
    tags = ["waymo", "perception-v2"]
    for key in ("time_of_day", "weather"):
        if stats.get(key):
            tags.append(f"{key}:{str(stats[key]).lower()}")
    map_df, _ = M.map_features_table([])
    return WaymoLog(
        source_dataset="waymo-perception-v2", source_id=segment, log_id=segment,
        location=stats.get("location") or "unknown", timestamps_us=grid, ego_x_m=ex, ego_y_m=ey, ego_z_m=ez,
        ego_yaw_rad=eyaw, ego_interpolated=einterp, vehicle=waymo_vehicle(), agents=agents, map=map_df,
        signals=M.signals_table([]).assign(frame_index=np.zeros(0, np.int32)), cameras=cams,
        camera_calibration=cal, tags=tuple(tags),
        source_files=tuple(str(component_path(root, c, segment)) for c in used),
        lineage={"labels": "inverse-rollout-model",
                 "ego_reference": "VehiclePoseComponent vehicle frame, origin taken as the rear-axle centre",
                 "ego_size": "Waymo SDC box 5.286 x 2.332 x 2.330 m (not in the v2 format)",
                 "components_used": used, "components_missing": missing, "components_failed": failed,
                 "components_present": present, "n_source_frames": int(len(t_src)),
                 "frame_time": "key.frame_timestamp_micros + 50 ms (pose mid-spin)"})
