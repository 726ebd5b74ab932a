"""The nuScenes CAN bus expansion: ``{dataroot}/can_bus/{scene}_{message}.json``.

Units on the bus: ``pose.pos`` [m, global map frame], ``pose.orientation`` quaternion
(w, x, y, z); ``vehicle_monitor.steering`` [deg], ``vehicle_speed`` [km/h], ``brake`` [bar],
``throttle`` [0..1000], turn signals 0/1; ``steeranglefeedback.value`` [rad]. Steering is
the steering-*wheel* angle, left positive.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdnex.converters.nuscenes.jsonstream import iter_records
from mdnex.errors import MdnexError

KMH_TO_MPS = 1.0 / 3.6
THROTTLE_FULL = 1000.0
NO_CAN_SCENES = frozenset([*range(161, 169), *range(170, 177), *range(309, 315)])
"""Scenes the CAN expansion does not cover (nuscenes-devkit ``can_bus_api``)."""
NO_VEHICLE_MONITOR_SCENES = frozenset([419])
ROUTE_MISALIGNED_SCENES = frozenset([
    71, 73, 74, 75, 76, 85, 100, 101, 106, 107, 108, 109, 110, 112, 113, 114, 115, 116, 117, 118, 119,
    261, 262, 263, 264, 276, 302, 303, 304, 305, 306, 334, 388, 389, 390, 436, 499, 500, 501, 502, 504,
    505, 506, 507, 508, 509, 510, 511, 512, 513, 514, 515, 517, 518, 547, 548, 549, 550, 551, 556, 557,
    558, 559, 560, 561, 562, 563, 564, 565, 730, 731, 733, 734, 735, 736, 737, 738, 778, 780, 781, 782,
    783, 784, 904, 905, 1073, 1074])
"""Scenes whose CAN route is misaligned with the ego pose by more than 5 m (devkit list, 87 scenes)."""
_SCENE = re.compile(r"^scene-(\d{4})$")


def scene_number(name: str) -> int | None:
    m = _SCENE.match(name)
    return int(m.group(1)) if m else None


def message_path(dataroot: Path, scene: str, message: str) -> Path:
    return Path(dataroot) / "can_bus" / f"{scene}_{message}.json"


def read_messages(path: Path, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Columns ``utime`` (int64) + ``fields`` (float64, vectors as (K, d)) of one CAN message file."""
    ut, vals = [], {f: [] for f in fields}
    for r in iter_records(path):
        try:
            ut.append(int(r["utime"]))
            for f in fields:
                vals[f].append(r[f])
        except (KeyError, TypeError, ValueError) as e:
            raise MdnexError(path, f"CAN message {len(ut)} lacks or mangles field {e}") from None
    out = {"utime": np.asarray(ut, dtype=np.int64)}
    for f in fields:
        try:
            out[f] = np.asarray(vals[f], dtype=np.float64)
        except (TypeError, ValueError):
            raise MdnexError(path, f"CAN field {f!r} is not numeric") from None
    if len(ut) > 1 and (np.diff(out["utime"]) < 0).any():
        order = np.argsort(out["utime"], kind="stable")
        out = {k: v[order] for k, v in out.items()}
    return out


@dataclass(frozen=True)
class CanBus:
    """What the converter uses of one scene's CAN files (any part may be missing: None)."""

    pose: dict | None                 # utime, pos (K, 3), orientation (K, 4)
    vehicle_monitor: dict | None      # utime, steering, vehicle_speed, brake, throttle, left/right_signal
    steer_feedback: dict | None       # utime, value

    @property
    def any(self) -> bool:
        return any(x is not None and len(x["utime"]) for x in (self.pose, self.vehicle_monitor, self.steer_feedback))


VM_FIELDS = ("steering", "vehicle_speed", "brake", "throttle", "left_signal", "right_signal")


def read_can(dataroot: Path, scene: str) -> CanBus:
    """Read the pose, vehicle_monitor and steeranglefeedback messages of a scene (absent files -> None)."""
    def opt(message, fields):
        p = message_path(dataroot, scene, message)
        if not p.exists():
            return None
        d = read_messages(p, fields)
        return d if len(d["utime"]) else None

    return CanBus(pose=opt("pose", ("pos", "orientation")),
                  vehicle_monitor=opt("vehicle_monitor", VM_FIELDS),
                  steer_feedback=opt("steeranglefeedback", ("value",)))


def _interp_inside(t_dst, t_src, v, max_gap_us):
    """Linear interpolation onto t_dst where t_dst lies inside the source span and no gap exceeds max_gap_us."""
    out = np.full(len(t_dst), np.nan)
    if t_src is None or len(t_src) == 0:
        return out
    if len(t_src) == 1:
        near = np.abs(t_dst - t_src[0]) <= max_gap_us // 2
        out[near] = v[0]
        return out
    j = np.clip(np.searchsorted(t_src, t_dst), 1, len(t_src) - 1)
    gap = t_src[j] - t_src[j - 1]
    ok = (t_dst >= t_src[0]) & (t_dst <= t_src[-1]) & (gap <= max_gap_us)
    out[ok] = np.interp(t_dst[ok].astype(np.float64), t_src.astype(np.float64), v)
    return out


def _nearest(t_dst, t_src, v, max_dt_us):
    out = np.full(len(t_dst), np.nan)
    if t_src is None or len(t_src) == 0:
        return out
    if len(t_src) > 1:
        j = np.clip(np.searchsorted(t_src, t_dst), 1, len(t_src) - 1)
        left = np.abs(t_dst - t_src[j - 1]) <= np.abs(t_src[j] - t_dst)
        j = np.where(left, j - 1, j)
    else:
        j = np.zeros(len(t_dst), int)
    ok = np.abs(t_src[j] - t_dst) <= max_dt_us
    out[ok] = v[j][ok]
    return out


def can_columns(can: CanBus, frame_ts_us: np.ndarray) -> dict[str, np.ndarray] | None:
    """FRAMES ``can_*`` columns at frame times; values outside the messages' span are NaN.

    Steering wheel angle [rad] from steeranglefeedback (~100 Hz), else vehicle_monitor.steering
    [deg]; speed [m/s], brake [bar] and throttle [0..1] from vehicle_monitor (2 Hz), linearly
    interpolated across gaps up to 1.5 s; turn signals from the nearest vehicle_monitor message
    within 0.5 s. ``can_interpolated`` marks frames with no vehicle_monitor message within 10 ms.
    """
    t = np.asarray(frame_ts_us, dtype=np.int64)
    vm, sf = can.vehicle_monitor, can.steer_feedback
    if vm is None and sf is None:
        return None
    cols = {}
    if sf is not None:
        cols["can_steering_wheel_rad"] = _interp_inside(t, sf["utime"], sf["value"], 100_000)
    elif vm is not None:
        cols["can_steering_wheel_rad"] = np.radians(_interp_inside(t, vm["utime"], vm["steering"], 1_500_000))
    if vm is not None:
        u = vm["utime"]
        cols["can_speed_mps"] = _interp_inside(t, u, vm["vehicle_speed"], 1_500_000) * KMH_TO_MPS
        cols["can_brake"] = _interp_inside(t, u, vm["brake"], 1_500_000)
        cols["can_throttle"] = _interp_inside(t, u, vm["throttle"], 1_500_000) / THROTTLE_FULL
        for side in ("left", "right"):
            v = _nearest(t, u, vm[f"{side}_signal"], 500_000)
            cols[f"can_{side}_signal"] = np.where(np.isnan(v), None, v > 0.5).astype(object)
        near = np.abs(_nearest(t, u, u.astype(np.float64), 10_000) - t) <= 10_000
        cols["can_interpolated"] = ~near
    else:
        cols["can_interpolated"] = np.ones(len(t), dtype=bool)
    return cols
