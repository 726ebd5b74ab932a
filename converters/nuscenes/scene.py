"""One nuScenes scene -> :class:`SourceLog` (source frame = the location's map frame).

Ego: CAN ``pose`` (50 Hz) resampled onto a 10 Hz grid from the first to the last keyframe;
where the CAN poses do not cover a frame (or the scene has none), the LIDAR_TOP ``ego_pose``
track (20 Hz) fills it and the frame is flagged ``pose_interpolated``. nuScenes poses refer
to the rear-axle centre already. Agents: ``sample_annotation`` keyframes (2 Hz) interpolated
to 10 Hz (linear position, shortest-arc yaw) inside each instance's annotated span.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.converters.assemble import SourceLog
from mdnex.converters.common import explanations_for, resample_track
from mdnex.converters.nuscenes import can as canbus
from mdnex.converters.nuscenes.classes import CLASS_MAP, agent_class  # noqa: F401 (re-exported)
from mdnex.converters.nuscenes.maps import ExpansionMap
from mdnex.converters.nuscenes.tables import CAMERA_CHANNEL, POSE_CHANNEL, NuScenesIndex
from mdnex.errors import MdnexError
from mdnex.format.records import CameraCalibration, VehicleSpec
from mdnex.geometry.se2 import wrap_angle, yaw_from_quaternion

CONVERTER_VERSION = "1.0.0"
GRID_US = int(round(C.DT_S * 1e6))
POSE_GAP_US = 250_000
"""A frame whose pose is interpolated across a source gap longer than this is flagged [us]."""
KEYFRAME_MATCH_US = 5_000
CAN_POSE_MAX_OFFSET_M = 3.0
"""CAN poses further than this from ego_pose (median over keyframes) are not trusted [m]."""
MAP_QUERY_MARGIN_M = C.REGION_MARGIN_M + 10.0
CAN_EXTRAPOLATE_US = 60_000
"""CAN poses are extrapolated this far past their span (the first CAN pose of a scene comes
~17 ms after its first keyframe) [us]; such frames are flagged ``pose_interpolated``."""


def _ego_track(t_src, pos, quat, grid, extrapolate_us: int = 0):
    """Resample a pose stream onto the grid. Returns (poses (N, 4), covered (N,), across_gap (N,)).

    Frames up to ``extrapolate_us`` outside the stream's span are extrapolated linearly from
    its two end samples (and count as covered).
    """
    yaw = yaw_from_quaternion(quat)
    o = np.argsort(t_src, kind="stable")
    t_src, pos, yaw = t_src[o], pos[o], yaw[o]
    keep = np.ones(len(t_src), bool)
    keep[1:] = np.diff(t_src) > 0
    t_src, pos, yaw = t_src[keep], pos[keep], yaw[keep]
    x, y, z, yw, inside = resample_track(t_src, grid, pos[:, 0], pos[:, 1], pos[:, 2], yaw)
    out = np.column_stack([x, y, z, yw])
    j = np.clip(np.searchsorted(t_src, grid), 1, max(len(t_src) - 1, 1))
    gap = (t_src[j] - t_src[j - 1]) if len(t_src) > 1 else np.full(len(grid), np.iinfo(np.int64).max)
    if extrapolate_us and len(t_src) >= 2:
        uyaw = np.unwrap(yaw)
        for a, b, side in ((0, 1, grid < t_src[0]), (-2, -1, grid > t_src[-1])):
            near = side & (np.abs(grid - (t_src[0] if a == 0 else t_src[-1])) <= extrapolate_us)
            if near.any():
                w = (grid[near] - t_src[a]) / float(t_src[b] - t_src[a])
                vals = [pos[a, k] + w * (pos[b, k] - pos[a, k]) for k in range(3)]
                out[near] = np.column_stack(vals + [wrap_angle(uyaw[a] + w * (uyaw[b] - uyaw[a]))])
                inside = inside | near
                gap = np.where(near, 0, gap)
    return out, inside, gap > POSE_GAP_US


def _camera(index: NuScenesIndex, scene_row: int, grid: np.ndarray, dataroot: Path):
    """CAMERA rows (nearest CAM_FRONT image within 50 ms per frame), calibration, missing-file count."""
    sd = index.sample_data[CAMERA_CHANNEL]
    sl = sd.of_scene(scene_row)
    ts = sd.timestamp_us[sl]
    if not len(ts):
        return None, None, 0
    j = np.clip(np.searchsorted(ts, grid), 1, max(len(ts) - 1, 1)) if len(ts) > 1 else np.zeros(len(grid), int)
    if len(ts) > 1:
        j = np.where(np.abs(grid - ts[j - 1]) <= np.abs(ts[j] - grid), j - 1, j)
    ok = np.abs(ts[j] - grid) <= C.CAMERA_MATCH_TOLERANCE_US
    files = sd.filename[sl]
    cache: dict[str, bytes | None] = {}
    rows, missing = [], 0
    for fi in np.flatnonzero(ok):
        name = files[j[fi]].decode()
        if name not in cache:
            try:
                cache[name] = (dataroot / name).read_bytes()
            except OSError:
                cache[name] = None
                missing += 1
        if cache[name] is not None:
            rows.append((int(fi), int(ts[j[fi]]), name, cache[name]))
    cam = pd.DataFrame(rows, columns=["frame_index", "timestamp_us", "source_file", "jpeg"])
    cam["frame_index"] = cam["frame_index"].astype(np.int32)
    k = sl.start
    cs = index.calibrated.get(sd.calibrated_sensor[k].decode())
    calib = None
    if cs and cs.get("camera_intrinsic"):
        K = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        w, h = (int(v) for v in sd.size_px[k])
        if (w, h) == (0, 0):
            w, h = 1600, 900  # nuScenes camera size when the table leaves it out
        T = np.eye(4)
        qw, qx, qy, qz = (float(v) for v in cs["rotation"])
        T[:3, :3] = _rotation(qw, qx, qy, qz)
        T[:3, 3] = cs["translation"]
        calib = CameraCalibration(name=CAMERA_CHANNEL, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                                  cy=float(K[1, 2]), width_px=w, height_px=h,
                                  ego_from_camera=tuple(float(v) for v in T.ravel()))
    return cam, calib, missing


def _rotation(w, x, y, z) -> np.ndarray:
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _agents(index: NuScenesIndex, name: str, sample_ts: np.ndarray, grid: np.ndarray) -> pd.DataFrame | None:
    rows, inst, box = index.scene_annotations(name)
    if not len(rows):
        return None
    t_ann = index.sample_ts[rows]
    order = np.lexsort((t_ann, inst))
    rows, inst, box, t_ann = rows[order], inst[order], box[order], t_ann[order]
    bounds = np.flatnonzero(inst[1:] != inst[:-1]) + 1
    out = []
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(inst)]):
        t, b = t_ann[lo:hi], box[lo:hi]
        keep = np.r_[True, np.diff(t) > 0]
        t, b = t[keep], b[keep]
        yaw = yaw_from_quaternion(b[:, 6:10])
        if len(t) == 1:
            fi = int(np.argmin(np.abs(grid - t[0])))
            if abs(int(grid[fi]) - int(t[0])) > C.CAMERA_MATCH_TOLERANCE_US:
                continue
            sel = np.array([fi])
            x, y, z, yw = b[:1, 0], b[:1, 1], b[:1, 2], yaw[:1]
            vx = vy = np.zeros(1)
            size = b[:1, 3:6]
        else:
            x, y, z, yw, inside = resample_track(t, grid, b[:, 0], b[:, 1], b[:, 2], yaw)
            sel = np.flatnonzero(inside)
            if not len(sel):
                continue
            x, y, z, yw = x[sel], y[sel], z[sel], yw[sel]
            g = grid[sel].astype(np.float64)
            size = np.column_stack([np.interp(g, t, b[:, k]) for k in (3, 4, 5)])
            if len(sel) > 1:
                vx, vy = np.gradient(x, g * 1e-6), np.gradient(y, g * 1e-6)
            else:
                vx = vy = np.zeros(1)
        near = np.abs(grid[sel][:, None] - t[None, :]).min(axis=1) <= KEYFRAME_MATCH_US
        token = inst[lo].decode()
        cat = index.instance_category.get(token, "")
        out.append(pd.DataFrame({
            "frame_index": sel.astype(np.int32), "track_id": token, "agent_class": agent_class(cat),
            "source_class": cat, "x_m": x, "y_m": y, "z_m": z, "yaw_rad": yw,
            # nuScenes box size order is [width, length, height]
            "length_m": size[:, 1], "width_m": size[:, 0], "height_m": size[:, 2],
            "vx_mps": vx, "vy_mps": vy, "valid": True, "interpolated": ~near}))
    return pd.concat(out, ignore_index=True) if out else None


def _tags_from_description(text: str) -> list[str]:
    out = []
    for part in text.replace(";", ",").split(","):
        t = "_".join(part.strip().lower().split())
        if t and len(t) <= 40:
            out.append(t)
    return out


def scene_log(index: NuScenesIndex, name: str, maps: dict[str, ExpansionMap],
              explanations: pd.DataFrame | None = None) -> SourceLog:
    """The :class:`SourceLog` of one scene. ``maps``: a per-worker cache location -> ExpansionMap."""
    dataroot = index.dataroot
    where = f"nuscenes {index.version} {name}"
    index.check_scene(name)
    scene = index.scene(name)
    row = index.scene_by_name[name]
    _, sample_ts = index.scene_samples(name)
    if len(sample_ts) < 2:
        raise MdnexError(where, f"has {len(sample_ts)} keyframes; at least 2 are needed")
    n = int((sample_ts[-1] - sample_ts[0]) // GRID_US) + 1
    grid = sample_ts[0] + np.arange(n, dtype=np.int64) * GRID_US
    tags = set(_tags_from_description(scene.get("description", "")))
    number = canbus.scene_number(name)

    # ego: ego_pose (LIDAR_TOP, 20 Hz) as the reference and fallback, CAN pose where it covers
    sd = index.sample_data[POSE_CHANNEL]
    sl = sd.of_scene(row)
    if sl.stop - sl.start < 2:
        sd, sl = index.sample_data[CAMERA_CHANNEL], index.sample_data[CAMERA_CHANNEL].of_scene(row)
    if sl.stop - sl.start < 2:
        raise MdnexError(where, "has fewer than 2 ego poses (no LIDAR_TOP or CAM_FRONT sample_data)")
    ep_ts, ep = index.ego_poses_for(sd.ego_pose[sl])
    ego, inside, gap = _ego_track(ep_ts, ep[:, :3], ep[:, 3:7], grid)
    pose_interp = ~inside | gap
    can = canbus.read_can(dataroot, name)
    ego_source = "ego_pose"
    if can.pose is not None and len(can.pose["utime"]) >= 2:
        cego, cin, cgap = _ego_track(can.pose["utime"], can.pose["pos"], can.pose["orientation"], grid,
                                     extrapolate_us=CAN_EXTRAPOLATE_US)
        # check the CAN track against ego_pose where both exist (misaligned logs exist)
        both = cin & inside
        off = np.hypot(cego[both, 0] - ego[both, 0], cego[both, 1] - ego[both, 1])
        if len(off) and np.median(off) > CAN_POSE_MAX_OFFSET_M:
            tags.add("can_pose_misaligned")
        else:
            use = cin & ~cgap
            if len(off):
                # ego_pose fills the frames CAN does not cover, shifted onto the CAN track so the
                # hand-over adds no jump to the labels
                shift = np.median(cego[both, :2] - ego[both, :2], axis=0)
                ego[~use, :2] += shift
            ego[use] = cego[use]
            exact = use & ~((grid < can.pose["utime"].min()) | (grid > can.pose["utime"].max()))
            pose_interp = ~exact
            ego_source = "can_pose"
    if not can.any:
        tags.add("no_can")
    elif can.vehicle_monitor is None:
        tags.add("no_vehicle_monitor")
    if number in canbus.ROUTE_MISALIGNED_SCENES:
        tags.add("can_route_misaligned")
    cols = canbus.can_columns(can, grid)
    can_df = None
    if cols is not None:
        can_df = pd.DataFrame({"frame_index": np.arange(n, dtype=np.int32), **cols})

    camera, calib, missing = _camera(index, row, grid, dataroot)
    if missing:
        tags.add("missing_images")
    if camera is None or not len(camera):
        tags.add("no_camera")

    location = index.location(name)
    map_path = dataroot / "maps" / "expansion" / f"{location}.json"
    if location not in maps:
        maps[location] = ExpansionMap(map_path)
    m = MAP_QUERY_MARGIN_M
    elements = maps[location].query((ego[:, 0].min() - m, ego[:, 1].min() - m, ego[:, 0].max() + m,
                                     ego[:, 1].max() + m))

    expl = explanations_for(explanations, name)
    log = index.logs.get(scene["log_token"], {})
    files = [f"{index.version}/{t}.json" for t in ("scene", "sample", "sample_data", "ego_pose",
                                                   "sample_annotation", "instance", "category")]
    files += [f"can_bus/{name}_{msg}.json" for msg in ("pose", "vehicle_monitor", "steeranglefeedback")
              if canbus.message_path(dataroot, name, msg).exists()]
    files.append(f"maps/expansion/{location}.json")
    return SourceLog(
        source="nuscenes", source_dataset=index.version, source_id=name,
        log_id=str(log.get("logfile") or scene["log_token"]), location=location,
        timestamps_us=grid, ego_global=ego, vehicle=VehicleSpec(),
        split=(C.Split.TEST if index.version == "v1.0-test" else C.Split.UNASSIGNED).value,
        pose_interpolated=pose_interp, agents=_agents(index, name, sample_ts, grid), map_elements=elements,
        camera=camera, camera_calibration=calib, can=can_df, explanations=expl,
        tags=tuple(sorted(tags)), source_files=tuple(files),
        lineage={"converter": {"name": "nuscenes", "version": CONVERTER_VERSION},
                 "scene_token": scene["token"], "log_token": scene["log_token"],
                 "description": scene.get("description", ""), "ego_source": ego_source,
                 "agents": "sample_annotation 2 Hz -> 10 Hz, linear position, shortest-arc yaw",
                 "box_size_order": "nuScenes [w, l, h] -> length_m, width_m, height_m",
                 "map_version": maps[location].version, "missing_images": int(missing)})
