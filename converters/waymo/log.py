"""The decoded form every Waymo reader produces, and its resampling onto the 10 Hz grid.

Readers decode tracks as (K, T) arrays at the source timestamps (box centres, source frame);
:func:`resample_tracks` puts them on the exact 0.1 s grid and :class:`WaymoLog` holds the
result until it becomes a ``converters.assemble.SourceLog``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.converters.assemble import SourceLog
from mdnex.errors import MdnexError
from mdnex.format.records import CameraCalibration, VehicleSpec
from mdnex.geometry.se2 import wrap_angle
from mdnex.io.tfrecord import TFRecordDamage

WAYMO_SDC_LENGTH_M = 5.286
WAYMO_SDC_WIDTH_M = 2.332
WAYMO_SDC_HEIGHT_M = 2.330
"""The Waymo SDC box [m] as logged in WOMD; used where a format carries no ego size (perception)."""
WHEELBASE_PER_LENGTH = 0.6
REAR_AXLE_TO_CENTER_PER_LENGTH = 0.3
"""Assumed ego geometry from the box length: wheelbase 0.6 L, rear axle 0.3 L behind the box centre
(symmetric overhangs; 5.286 m -> 3.17 m wheelbase, 1.59 m offset)."""
GRID_US = int(round(C.DT_S * 1e6))
STEP_TOLERANCE_US = 60_000
"""A grid time gets an interpolated state only between source samples at most this far apart
around it, plus this gap [us]; otherwise the state is invalid."""
SNAP_US = 25_000
"""A grid time this close [us] to a lone valid source sample takes that sample."""


def waymo_vehicle(length_m: float = WAYMO_SDC_LENGTH_M, width_m: float = WAYMO_SDC_WIDTH_M,
                  height_m: float = WAYMO_SDC_HEIGHT_M) -> VehicleSpec:
    """Ego geometry from a box size, with the documented wheelbase / offset ratios."""
    return VehicleSpec(length_m=float(length_m), width_m=float(width_m), height_m=float(height_m),
                       wheelbase_m=WHEELBASE_PER_LENGTH * float(length_m),
                       rear_axle_to_center_m=REAR_AXLE_TO_CENTER_PER_LENGTH * float(length_m))


def grid_times(t_src_us: np.ndarray) -> np.ndarray:
    """The 10 Hz grid from the first source time up to the last (int64 us)."""
    t0, t1 = int(t_src_us[0]), int(t_src_us[-1])
    n = (t1 - t0 + STEP_TOLERANCE_US // 2) // GRID_US + 1
    return t0 + GRID_US * np.arange(max(n, 1), dtype=np.int64)


def resample_tracks(t_src_us: np.ndarray, t_dst_us: np.ndarray, values: dict[str, np.ndarray],
                    valid: np.ndarray, angles: tuple[str, ...] = ("yaw_rad",),
                    rates: dict[str, str] | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Linear interpolation of (K, T) tracks to new times; angles on the shortest arc.

    A destination time between two valid source samples (at most one step plus
    STEP_TOLERANCE_US apart) is interpolated; next to a single valid sample (within
    SNAP_US, e.g. the first or last state of a track) it takes that sample, moved by its
    rate (``rates``: value name -> rate name, e.g. x_m -> vx_mps). Returns (values (K, M),
    valid (K, M)). This resampling is not flagged as interpolation: Waymo steps are
    nominally 10 Hz with millisecond jitter.
    """
    rates = rates if rates is not None else {"x_m": "vx_mps", "y_m": "vy_mps"}
    t_src = np.asarray(t_src_us, np.int64)
    t_dst = np.asarray(t_dst_us, np.int64)
    T = len(t_src)
    if T == 1:
        idx0 = idx1 = np.zeros(len(t_dst), int)
        w = np.zeros(len(t_dst))
    else:
        idx1 = np.clip(np.searchsorted(t_src, t_dst, side="left"), 1, T - 1)
        idx0 = idx1 - 1
        span = (t_src[idx1] - t_src[idx0]).astype(np.float64)
        w = np.clip((t_dst - t_src[idx0]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    dt0 = (t_dst - t_src[idx0]) * 1e-6
    dt1 = (t_dst - t_src[idx1]) * 1e-6
    gap_ok = (t_src[idx1] - t_src[idx0]) <= GRID_US + STEP_TOLERANCE_US
    inside = (t_dst >= t_src[0]) & (t_dst <= t_src[-1])
    v0, v1 = valid[:, idx0], valid[:, idx1]
    both = v0 & v1 & gap_ok & inside
    one0 = ~both & v0 & (np.abs(dt0) * 1e6 <= SNAP_US)
    one1 = ~both & ~one0 & v1 & (np.abs(dt1) * 1e6 <= SNAP_US)
    ok = both | one0 | one1
    out = {}
    for name, arr in values.items():
        a0, a1 = arr[:, idx0], arr[:, idx1]
        if name in angles:
            # Non-finite angles only occur on invalid samples; keep them out of the modulo.
            a0 = np.where(np.isfinite(a0), a0, 0.0)
            a1 = np.where(np.isfinite(a1), a1, 0.0)
            r = wrap_angle(a0 + w * wrap_angle(a1 - a0))
        else:
            r = a0 + w * (a1 - a0)
        e0, e1 = a0, a1
        if name in rates and rates[name] in values:
            e0 = a0 + np.nan_to_num(values[rates[name]][:, idx0]) * dt0
            e1 = a1 + np.nan_to_num(values[rates[name]][:, idx1]) * dt1
        r = np.where(one0, e0, np.where(one1, e1, r))
        out[name] = np.where(ok, r, np.nan)
    return out, ok


AGENT_VALUES = ("x_m", "y_m", "z_m", "yaw_rad", "length_m", "width_m", "height_m", "vx_mps", "vy_mps")


def agents_frame(track_ids: list[str], classes: list[tuple[str, str]], t_src_us: np.ndarray,
                 t_dst_us: np.ndarray, values: dict[str, np.ndarray], valid: np.ndarray) -> pd.DataFrame:
    """Long agents table (valid rows only) on the grid, from (K, T) source tracks (source frame)."""
    finite = np.isfinite(values["x_m"]) & np.isfinite(values["y_m"]) & np.isfinite(values["yaw_rad"])
    res, ok = resample_tracks(t_src_us, t_dst_us, values, np.asarray(valid, bool) & finite)
    k, m = np.nonzero(ok)
    cls = np.array([c[0] for c in classes], dtype=object)
    src = np.array([c[1] for c in classes], dtype=object)
    ids = np.array(track_ids, dtype=object)
    df = pd.DataFrame({"frame_index": m.astype(np.int32), "track_id": ids[k] if len(ids) else [],
                       "agent_class": cls[k] if len(cls) else [], "source_class": src[k] if len(src) else []})
    for name in AGENT_VALUES:
        df[name] = res[name][k, m]
    df["valid"] = True
    df["interpolated"] = False
    return df.sort_values(["frame_index", "track_id"], kind="stable").reset_index(drop=True)


@dataclass
class CameraFrame:
    """A source camera image: its capture time [us], JPEG bytes as stored, and where it came from."""

    timestamp_us: int
    jpeg: bytes
    source_file: str


@dataclass
class WaymoLog:
    """One decoded Waymo log on the 10 Hz grid; everything spatial is in the source frame.

    Ego arrays are (N,) rear-axle poses [m, rad]; ``agents`` holds box centres; ``signals``
    has a ``frame_index``; ``map`` has a shapely ``geometry`` column.
    """

    source_dataset: str
    source_id: str
    log_id: str
    location: str
    timestamps_us: np.ndarray
    ego_x_m: np.ndarray
    ego_y_m: np.ndarray
    ego_z_m: np.ndarray
    ego_yaw_rad: np.ndarray
    ego_interpolated: np.ndarray
    vehicle: VehicleSpec
    agents: pd.DataFrame
    map: pd.DataFrame
    signals: pd.DataFrame
    cameras: list[CameraFrame] = field(default_factory=list)
    camera_calibration: CameraCalibration | None = None
    tags: tuple[str, ...] = ()
    source_files: tuple[str, ...] = ()
    lineage: dict[str, Any] = field(default_factory=dict)
    source_damage: tuple[TFRecordDamage, ...] = ()
    """Damaged TFRecord stretches the log was read around (perception segments)."""

    def __post_init__(self) -> None:
        n = len(self.timestamps_us)
        for name in ("ego_x_m", "ego_y_m", "ego_z_m", "ego_yaw_rad", "ego_interpolated"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{self.source_id}: {name} has {len(getattr(self, name))} values, expected {n}")
        if not np.all(np.isfinite(self.ego_x_m) & np.isfinite(self.ego_y_m) & np.isfinite(self.ego_yaw_rad)):
            raise ValueError(f"{self.source_id}: ego track has non-finite poses")

    @property
    def n_frames(self) -> int:
        return len(self.timestamps_us)


def _interp_extrapolate(t: np.ndarray, ts: np.ndarray, v: np.ndarray) -> np.ndarray:
    """np.interp, continued linearly past the last sample (the grid may end up to 30 ms after it)."""
    out = np.interp(t, ts, v)
    late = t > ts[-1]
    if late.any() and len(ts) > 1 and ts[-1] > ts[-2]:
        rate = (v[-1] - v[-2]) / (ts[-1] - ts[-2])
        out[late] = v[-1] + rate * (t[late] - ts[-1])
    return out


def ego_track(t_src_us: np.ndarray, cx: np.ndarray, cy: np.ndarray, cz: np.ndarray, yaw: np.ndarray,
              valid: np.ndarray, rear_axle_to_center_m: float, where: str):
    """Grid times and the rear-axle ego track from source box centres (or rear-axle poses with offset 0).

    Invalid source steps are bridged by interpolation and flagged ``interpolated``; the grid is
    trimmed to the span of valid ego states. Returns (t_grid_us, x, y, z, yaw, interpolated).
    """

    # Non-finite states count as missing (bridged below), never as poses.
    valid = np.asarray(valid, bool) & np.isfinite(cx) & np.isfinite(cy) & np.isfinite(yaw)
    cz = np.where(np.isfinite(cz), cz, 0.0)
    if valid.sum() < 2:
        raise MdnexError(where, f"ego track has {int(valid.sum())} valid states, need at least 2")
    idx = np.nonzero(valid)[0]
    ts = np.asarray(t_src_us, np.int64)[idx]
    off = float(rear_axle_to_center_m)
    ax = cx[idx] - off * np.cos(yaw[idx])
    ay = cy[idx] - off * np.sin(yaw[idx])
    grid = grid_times(ts)
    vals = {"x": ax[None], "y": ay[None], "z": cz[idx][None], "yaw_rad": yaw[idx][None]}
    if len(ts) > 1:
        # Finite-difference rates move a lone end sample onto a grid time a few ms away.
        for k in ("x", "y"):
            vals["v" + k] = np.gradient(vals[k][0], ts * 1e-6)[None]
    res, ok = resample_tracks(ts, grid, vals, np.ones((1, len(ts)), bool), rates={"x": "vx", "y": "vy"})
    # Bridging a dropout of the ego is allowed (flagged), unlike for other agents.
    if not ok.all():
        uy = np.unwrap(yaw[idx])
        for name, src in (("x", ax), ("y", ay), ("z", cz[idx]), ("yaw_rad", uy)):
            res[name] = _interp_extrapolate(grid, ts, src)[None]
        res["yaw_rad"] = wrap_angle(res["yaw_rad"])
    return grid, res["x"][0], res["y"][0], res["z"][0], res["yaw_rad"][0], ~ok[0]


def sdc_ego_track(t_src_us: np.ndarray, values: dict[str, np.ndarray], valid: np.ndarray, sdc: int,
                  where: str):
    """Vehicle spec and 10 Hz rear-axle track of the SDC row of a (tracks, steps) state table.

    ``values`` holds (A, T) arrays x_m, y_m, z_m, yaw_rad (box centres), length_m, width_m,
    height_m; ``valid`` is (A, T) bool. Returns (vehicle, (grid, x, y, z, yaw, interpolated)).
    """

    length = values["length_m"][sdc]
    ok = valid[sdc] & np.isfinite(length) & (length > 0)
    if ok.sum() < 2:
        raise MdnexError(where, f"ego track has {int(ok.sum())} valid states, need at least 2")
    vehicle = waymo_vehicle(np.nanmedian(length[ok]), np.nanmedian(values["width_m"][sdc][ok]),
                            np.nanmedian(values["height_m"][sdc][ok]))
    track = ego_track(t_src_us, values["x_m"][sdc], values["y_m"][sdc], values["z_m"][sdc],
                      values["yaw_rad"][sdc], ok, vehicle.rear_axle_to_center_m, where)
    return vehicle, track


def match_cameras(grid_us: np.ndarray, cameras: list[CameraFrame]) -> pd.DataFrame:
    """CAMERA rows: each grid frame takes the nearest image within CAMERA_MATCH_TOLERANCE_US."""
    cols = {"frame_index": np.zeros(0, np.int32), "timestamp_us": np.zeros(0, np.int64),
            "source_file": [], "jpeg": []}
    if not cameras:
        return pd.DataFrame(cols)
    cam_t = np.array([c.timestamp_us for c in cameras], np.int64)
    order = np.argsort(cam_t, kind="stable")
    cam_t = cam_t[order]
    j = np.clip(np.searchsorted(cam_t, grid_us), 1, max(len(cam_t) - 1, 1))
    if len(cam_t) == 1:
        best = np.zeros(len(grid_us), int)
    else:
        best = np.where(np.abs(cam_t[j - 1] - grid_us) <= np.abs(cam_t[j] - grid_us), j - 1, j)
    ok = np.abs(cam_t[best] - grid_us) <= C.CAMERA_MATCH_TOLERANCE_US
    fi = np.nonzero(ok)[0]
    chosen = [cameras[order[b]] for b in best[fi]]
    return pd.DataFrame({"frame_index": fi.astype(np.int32),
                         "timestamp_us": np.array([c.timestamp_us for c in chosen], np.int64),
                         "source_file": [c.source_file for c in chosen], "jpeg": [c.jpeg for c in chosen]})


def to_source_log(log: WaymoLog, source: str = "waymo"):
    """The assembler's ``SourceLog`` for a decoded Waymo log."""
    signals = log.signals
    if signals is not None and len(signals):
        signals = signals[["frame_index", "lane_id", "state", "stop_x_m", "stop_y_m"]]
    else:
        signals = None
    camera = match_cameras(log.timestamps_us, log.cameras)
    return SourceLog(
        source=source, source_dataset=log.source_dataset, source_id=log.source_id, log_id=log.log_id,
        location=log.location, timestamps_us=np.asarray(log.timestamps_us, np.int64),
        ego_global=np.column_stack([log.ego_x_m, log.ego_y_m, log.ego_z_m, log.ego_yaw_rad]),
        vehicle=log.vehicle, pose_interpolated=np.asarray(log.ego_interpolated, bool),
        agents=log.agents if len(log.agents) else None,
        map_elements=log.map if len(log.map) else None, signals=signals,
        camera=camera if len(camera) else None, camera_calibration=log.camera_calibration,
        tags=tuple(log.tags), source_files=tuple(log.source_files), lineage=dict(log.lineage))

