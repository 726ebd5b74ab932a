"""Waymo perception ``Frame`` segments (one TFRecord file, ~20 s at 10 Hz) -> :class:`WaymoLog`.

``Frame.pose`` maps the vehicle frame (x forward, y left, z up) to the world frame; its
origin is taken as the rear-axle centre, as the Waymo end-to-end format states for its ego
frame, so no offset is applied. ``laser_labels`` are 7-DoF boxes in that vehicle frame and
are moved to the world frame with the same pose. ``map_features`` (first frame only) are in
the world frame; when ``map_pose_offset`` is present it is added to all positions so ego and
agents line up with the map. The FRONT camera gives the episode images.

A damaged segment file (CRC mismatch, truncation) keeps the frames before the damage, and with
``resync`` also those after it; short holes are bridged, the log is tagged ``truncated_source``
and converts only when the frames kept span :data:`MIN_DAMAGED_LOG_S`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from mdnex.converters.waymo import mapping as M
from mdnex.converters.waymo.log import AGENT_VALUES, CameraFrame, WaymoLog, agents_frame, ego_track, waymo_vehicle
from mdnex.errors import MdnexError
from mdnex.format.records import CameraCalibration
from mdnex.geometry.se2 import wrap_angle
from mdnex.io import tfrecord
from mdnex.io import waymo_protos as wp

FRONT = 1
POSE_TIME_OFFSET_US = 50_000
"""Frame time = ``timestamp_micros`` (start of the top-lidar spin) + this: ``Frame.pose`` holds the
pose of roughly the middle of the 100 ms spin, and the camera exposures are centred near it."""
CAMERA_NAMES = wp.enum_names(wp.CameraName, "Name")
MAX_BRIDGED_HOLE_US = 500_000
"""Damaged segments: frames on both sides of a time hole up to this long [us] stay one log (the
missing frames are bridged like ego dropouts, flagged ``pose_interpolated``); a longer hole splits
the frames and the longest part is kept, so no long stretch of ego motion is invented."""
MIN_DAMAGED_LOG_S = 4.0
"""A damaged segment converts only when the frames kept span at least this long [s]: an episode's
goal lies 2 s before its end and the goal test opens 2 s before that (metrics/rules/v1.yaml)."""
TRUNCATED_TAG = "truncated_source"
"""Tag of the episodes of a damaged segment: part of the segment's frames is missing."""
_OPTICAL_TO_WAYMO_CAMERA = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
"""mdnex camera axes (x right, y down, z forward) expressed in Waymo camera axes (x forward, y left, z up)."""


def transform_matrix(t, where: str) -> np.ndarray:
    """(4, 4) from a ``Transform`` (16 row-major values)."""
    vals = np.asarray(t.transform, float)
    if vals.shape != (16,) or not np.isfinite(vals).all():
        raise MdnexError(where, f"transform must hold 16 finite values, got {vals.size}")
    return vals.reshape(4, 4)


def yaw_of(m: np.ndarray) -> float:
    return float(np.arctan2(m[1, 0], m[0, 0]))


def camera_calibration(cal, where: str) -> CameraCalibration:
    """mdnex calibration of a Waymo ``CameraCalibration`` (extrinsic re-expressed for optical axes)."""
    intr = list(cal.intrinsic)
    if len(intr) < 4:
        raise MdnexError(where, f"camera {CAMERA_NAMES.get(cal.name, cal.name)} intrinsic has {len(intr)} values")
    ego_from_cam = transform_matrix(cal.extrinsic, where) @ _OPTICAL_TO_WAYMO_CAMERA
    return CameraCalibration(name=CAMERA_NAMES.get(cal.name, str(cal.name)), fx=intr[0], fy=intr[1], cx=intr[2],
                             cy=intr[3], width_px=int(cal.width), height_px=int(cal.height),
                             ego_from_camera=tuple(float(v) for v in ego_from_cam.ravel()),
                             distortion=tuple(float(v) for v in intr[4:9]))


@dataclass
class FrameContents:
    """What one Frame contributes: pose (world_from_vehicle), images, labels (vehicle frame)."""

    timestamp_us: int
    world_from_vehicle: np.ndarray
    context_name: str
    images: dict[str, tuple[float, bytes]] = field(default_factory=dict)
    labels: pd.DataFrame | None = None
    map_features: list = field(default_factory=list)
    map_pose_offset: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    calibrations: dict = field(default_factory=dict)


def labels_table(labels) -> pd.DataFrame:
    """laser_labels -> id, class, source class, box (vehicle frame), speed (vehicle axes)."""
    rows = []
    for lab in labels:
        b, md = lab.box, lab.metadata
        cls, src = M.LABEL_CLASSES.get(lab.type, ("other", f"TYPE_{lab.type}"))
        rows.append((lab.id, cls, src, b.center_x, b.center_y, b.center_z, b.heading, b.length, b.width, b.height,
                     md.speed_x, md.speed_y, lab.num_lidar_points_in_box))
    return pd.DataFrame(rows, columns=["track_id", "agent_class", "source_class", "x_m", "y_m", "z_m", "yaw_rad",
                                       "length_m", "width_m", "height_m", "vx_mps", "vy_mps", "num_lidar_points"])


def frame_contents(frame, where: str, cameras: tuple[str, ...] | None = None) -> FrameContents:
    """Decode the parts of a Frame that mdnex uses; ``cameras`` limits the images kept (None: all)."""
    ctx = frame.context
    fc = FrameContents(timestamp_us=int(frame.timestamp_micros),
                       world_from_vehicle=transform_matrix(frame.pose, f"{where}: Frame.pose"),
                       context_name=ctx.name)
    for img in frame.images:
        name = CAMERA_NAMES.get(img.name, str(img.name))
        if cameras is None or name in cameras:
            fc.images[name] = (float(img.pose_timestamp), bytes(img.image))
    fc.labels = labels_table(frame.laser_labels)
    fc.map_features = list(frame.map_features)
    if frame.HasField("map_pose_offset"):
        o = frame.map_pose_offset
        fc.map_pose_offset = np.array([o.x, o.y, o.z])
    if ctx.HasField("stats"):
        s = ctx.stats
        fc.stats = {"time_of_day": s.time_of_day, "location": s.location, "weather": s.weather,
                    "laser_object_counts": {M.LABEL_CLASSES.get(c.type, ("", str(c.type)))[1]: c.count
                                            for c in s.laser_object_counts}}
    fc.calibrations = {CAMERA_NAMES.get(c.name, str(c.name)): c for c in ctx.camera_calibrations}
    return fc


def parse_frame(payload: bytes, where: str):
    try:
        return wp.Frame.FromString(payload)
    except Exception as e:  # protobuf DecodeError and friends
        raise MdnexError(where, f"not a valid Frame proto ({type(e).__name__})") from None


def read_segment(path: str | Path, cameras: tuple[str, ...] | None = ("FRONT",),
                 resync: bool = False) -> tuple[list[FrameContents], list[tfrecord.TFRecordDamage]]:
    """The readable frames of a segment file, in time order, keeping only the images of ``cameras``,
    and the damaged stretches met: the first one ends the read, or with ``resync`` each is skipped."""
    out: list[FrameContents] = []
    damage: list[tfrecord.TFRecordDamage] = []
    try:
        for off, payload in tfrecord.iter_records(path, resync=resync, skipped=damage):
            out.append(frame_contents(parse_frame(payload, f"{path}@{off}"), f"{path}@{off}", cameras))
    except tfrecord.TFRecordDamage as e:
        damage.append(e)
    if not out:
        raise damage[0] if damage else MdnexError(path, "empty TFRecord file (no frames)")
    out.sort(key=lambda f: f.timestamp_us)
    ts = np.array([f.timestamp_us for f in out])
    if np.any(np.diff(ts) <= 0):
        raise MdnexError(path, "frames with duplicate timestamp_micros")
    names = {f.context_name for f in out}
    if len(names) > 1:
        raise MdnexError(path, f"frames of {len(names)} different segments in one file")
    return out, damage


def _longest_run(frames: list[FrameContents]) -> list[FrameContents]:
    """The longest stretch of frames (the earliest on ties) without a hole over MAX_BRIDGED_HOLE_US."""
    t = np.array([f.timestamp_us for f in frames])
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(t) > MAX_BRIDGED_HOLE_US) + 1, [len(frames)]])
    k = int(np.argmax(np.diff(bounds)))
    return frames[bounds[k]:bounds[k + 1]]


def _labels_world(frames: list[FrameContents], offset: np.ndarray):
    """(ids, classes, values (K, T), valid (K, T)) of laser labels moved to the world frame."""
    T = len(frames)
    per = []
    for t, f in enumerate(frames):
        lab = f.labels
        if lab is None or not len(lab):
            continue
        m = f.world_from_vehicle
        p = np.column_stack([lab["x_m"], lab["y_m"], lab["z_m"], np.ones(len(lab))]) @ m.T
        v = np.column_stack([lab["vx_mps"], lab["vy_mps"]]) @ m[:2, :2].T
        per.append(pd.DataFrame({"t": t, "track_id": lab["track_id"], "agent_class": lab["agent_class"],
                                 "source_class": lab["source_class"], "x_m": p[:, 0] + offset[0],
                                 "y_m": p[:, 1] + offset[1], "z_m": p[:, 2] + offset[2],
                                 "yaw_rad": wrap_angle(lab["yaw_rad"].to_numpy() + yaw_of(m)),
                                 "length_m": lab["length_m"], "width_m": lab["width_m"],
                                 "height_m": lab["height_m"], "vx_mps": v[:, 0], "vy_mps": v[:, 1]}))
    if not per:
        return [], [], {k: np.zeros((0, T)) for k in AGENT_VALUES}, np.zeros((0, T), bool)
    long = pd.concat(per, ignore_index=True).drop_duplicates(subset=["track_id", "t"])
    ids, k = np.unique(long["track_id"].to_numpy().astype(str), return_inverse=True)
    first = long.groupby("track_id", sort=True).first()
    classes = list(zip(first["agent_class"], first["source_class"]))
    values = {}
    for name in AGENT_VALUES:
        arr = np.full((len(ids), T), np.nan)
        arr[k, long["t"].to_numpy()] = long[name].to_numpy(float)
        values[name] = arr
    valid = np.zeros((len(ids), T), bool)
    valid[k, long["t"].to_numpy()] = True
    return list(ids), classes, values, valid


def segment_to_log(path: str | Path, resync: bool = False) -> WaymoLog:
    """Decode a perception segment file into a :class:`WaymoLog`.

    A damaged file gives the log of the frames kept around the damage (``source_damage`` lists it)
    or, when they span less than MIN_DAMAGED_LOG_S, raises one line naming the damage.
    """
    path = str(path)
    read, damage = read_segment(path, resync=resync)
    frames = _longest_run(read) if damage else read
    span_s = (frames[-1].timestamp_us - frames[0].timestamp_us) * 1e-6
    if damage and span_s < MIN_DAMAGED_LOG_S:
        raise MdnexError(path, f"{'; '.join(d.what for d in damage)}; the intact frames span {span_s:.1f} s, "
                               f"under the {MIN_DAMAGED_LOG_S:g} s a damaged segment needs: segment not converted")
    name = frames[0].context_name or Path(path).stem
    poses = np.stack([f.world_from_vehicle for f in frames])
    offset = next((f.map_pose_offset for f in read if f.map_pose_offset is not None), None)
    map_feats = next((f.map_features for f in read if f.map_features), [])
    off = offset if (offset is not None and map_feats) else np.zeros(3)
    t_src = np.array([f.timestamp_us for f in frames], np.int64) + POSE_TIME_OFFSET_US
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    vehicle = waymo_vehicle()
    grid, ex, ey, ez, eyaw, einterp = ego_track(
        t_src, poses[:, 0, 3] + off[0], poses[:, 1, 3] + off[1], poses[:, 2, 3] + off[2], yaw,
        np.ones(len(frames), bool), 0.0, f"{path}: segment {name}")
    ids, classes, values, valid = _labels_world(frames, off)
    agents = agents_frame(ids, classes, t_src, grid, values, valid)
    map_df, map_report = M.map_features_table(map_feats)
    map_df = M.add_lane_polygons(map_df)
    cams = []
    for f in frames:
        if "FRONT" in f.images:
            pose_t, jpeg = f.images["FRONT"]
            t_img = int(round(pose_t * 1e6)) if pose_t > 0 else f.timestamp_us + POSE_TIME_OFFSET_US
            cams.append(CameraFrame(t_img, jpeg, path))
    cal = next((f.calibrations["FRONT"] for f in read if "FRONT" in f.calibrations), None)
    stats = frames[0].stats
    tags = ["waymo", "perception"]
    for key in ("time_of_day", "weather"):
        if stats.get(key):
            tags.append(f"{key}:{stats[key].lower()}")
    lineage_damage: dict[str, dict] = {}
    if damage:
        tags.append(TRUNCATED_TAG)
        lineage_damage["source_damage"] = {"errors": [d.what for d in damage], "resync": resync,
                                           "frames_read": len(read), "frames_kept": len(frames),
                                           "span_kept_s": round(span_s, 3)}
    return WaymoLog(
        source_dataset="waymo-perception", source_id=name, log_id=name,
        location=stats.get("location") or "unknown", timestamps_us=grid, ego_x_m=ex, ego_y_m=ey, ego_z_m=ez,
        ego_yaw_rad=eyaw, ego_interpolated=einterp, vehicle=vehicle, agents=agents, map=map_df,
        signals=M.signals_table([]).assign(frame_index=np.zeros(0, np.int32)), cameras=cams,
        camera_calibration=camera_calibration(cal, path) if cal is not None else None,
        tags=tuple(tags), source_files=(path,), source_damage=tuple(damage),
        lineage={"labels": "inverse-rollout-model",
                 "ego_reference": "Frame.pose vehicle frame, origin taken as the rear-axle centre",
                 "ego_size": "Waymo SDC box 5.286 x 2.332 x 2.330 m (not in the Frame format)",
                 "n_source_frames": len(frames), "map_features": map_report,
                 "frame_time": "timestamp_micros + 50 ms (pose mid-spin)",
                 "map_pose_offset_applied": [float(v) for v in off] if offset is not None and map_feats else None,
                 "stats": stats, "agents_from": "laser_labels (vehicle frame -> world via Frame.pose)",
                 **lineage_damage})
