"""Physical-plausibility check of a 10 Hz ego track: speed, acceleration and yaw-rate limits.

Finite differences of the logged rear-axle poses, step k = frames (k, k + 1):
speed ``|p[k+1] - p[k]| / dt``, acceleration ``|v[k] - v[k-1]| / dt`` (the velocity vector,
so a backward jump counts in full) and yaw rate ``|wrap(yaw[k+1] - yaw[k])| / dt``. A step
beyond a limit names the frame it ends on (k + 1). The limits sit far beyond what a road vehicle
does (about 1 g of braking or cornering, ~0.5 rad/s at walking pace on full lock) and above the
finite-difference jitter of real logs (CAN poses of nuScenes scene-0061 reach 19.8 m/s^2), so
only pose jumps trip them: a 1.9 m jump in one step at 8 m/s is ~110 m/s^2.
"""

from __future__ import annotations

import numpy as np

from mdnex import constants as C
from mdnex.geometry.se2 import wrap_angle

TAG = C.IMPLAUSIBLE_MOTION_TAG
"""Episode tag of a log with at least one implausible step."""
MAX_SPEED_MPS = 60.0
"""Speed limit [m/s] (216 km/h)."""
MAX_ACCEL_MPS2 = 30.0
"""Acceleration limit [m/s^2] (about 3 g), on the velocity vector."""
MAX_YAW_RATE_RADPS = 1.5
"""Yaw-rate limit [rad/s]."""


def implausible_frames(t_us: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray) -> dict:
    """Frames ending an implausible step, per limit, and the worst values.

    Args: (N,) timestamps [us], rear-axle x, y [m] and yaw [rad]. Returns
    ``{"frames": [...], "first_frame": int | None, "speed": [...], "accel": [...],
    "yaw_rate": [...], "max_speed_mps", "max_accel_mps2", "max_yaw_rate_radps", "limits"}``.
    """
    t = np.asarray(t_us, np.float64) * 1e-6
    dt = np.diff(t)
    dt = np.where(dt > 0, dt, np.nan)
    v = np.column_stack([np.diff(np.asarray(x_m, float)), np.diff(np.asarray(y_m, float))]) / dt[:, None]
    speed = np.hypot(v[:, 0], v[:, 1])
    accel = np.r_[0.0, np.hypot(*(np.diff(v, axis=0) / dt[1:, None]).T)] if len(v) > 1 else np.zeros(len(v))
    yaw_rate = np.abs(wrap_angle(np.diff(np.asarray(yaw_rad, float)))) / dt
    out = {"limits": {"speed_mps": MAX_SPEED_MPS, "accel_mps2": MAX_ACCEL_MPS2, "yaw_rate_radps": MAX_YAW_RATE_RADPS}}
    bad = np.zeros(len(speed), bool)
    for name, val, lim in (("speed", speed, MAX_SPEED_MPS), ("accel", accel, MAX_ACCEL_MPS2),
                           ("yaw_rate", yaw_rate, MAX_YAW_RATE_RADPS)):
        hit = ~(val <= lim)  # a non-finite value (repeated timestamp) is implausible too
        out[name] = (np.flatnonzero(hit) + 1).tolist()
        bad |= hit
    frames = (np.flatnonzero(bad) + 1).tolist()
    out.update(frames=frames, first_frame=frames[0] if frames else None,
               max_speed_mps=round(float(np.nanmax(speed, initial=0.0)), 3),
               max_accel_mps2=round(float(np.nanmax(accel, initial=0.0)), 3),
               max_yaw_rate_radps=round(float(np.nanmax(yaw_rate, initial=0.0)), 3))
    return out
