"""nuScenes-derived ScenarioNet ego: measure its CAN clock and put it on the agents' clock.

ScenarioNet's nuScenes converter fills the ego with every 5th CAN ``pose`` message (nominally
50 Hz, really about 49 Hz: 102.1 ms per step on scene-0061) but files it under the agents' 0.1 s
grid, index by index; the last steps, which the CAN stream does not reach, keep keyframe-
interpolated ``ego_pose`` values on the agents' clock. The pickle stores no ego timestamps
(``metadata.ts`` is the one 0.1 s grid of all tracks), so the CAN step is measured from that
tail: the tail starts where the ego, driving forward, steps backwards along its heading (back in
time) in one step, and each tail pose, at a known agent time t, is located on the CAN path at a
fractional CAN step s, so one CAN step lasts t / s. The CAN poses, stamped j x step, are then resampled onto the grid.
The first CAN pose is taken to coincide with the first grid time (it comes ~17 ms after the
first keyframe, which shifts the realigned track by at most that).
"""

from __future__ import annotations

import numpy as np

from mdnex.geometry.se2 import wrap_angle

TAG = "ego_clock_realigned"
"""Episode tag of a log whose ego was moved from the CAN clock onto the agents' clock."""
TAIL_SEARCH_STEPS = 12
"""The tail's backward step is looked for among the last this many steps."""
MIN_STEP_M = 0.05
"""The backward step must be at least this long [m], after a forward step; a tail pose is located
only on a CAN segment at least this long (0.5 m/s at 10 Hz), so standstill jitter measures nothing."""
MAX_LATERAL_M = 1.0
"""... and only when it lies within this distance of the CAN path [m]."""
STEP_RANGE_S = (0.1, 0.125)
"""Accepted CAN step [s] (every 5th message of a 40-50 Hz stream); anything else is not used."""


def _locate(q: np.ndarray, path: np.ndarray) -> tuple[float, float, float]:
    """(fractional index, distance [m], segment length [m]) of the point of ``path`` nearest ``q``."""
    a, ab = path[:-1], np.diff(path, axis=0)
    l2 = (ab * ab).sum(axis=1)
    u = np.clip(((q - a) * ab).sum(axis=1) / np.where(l2 > 0, l2, np.inf), 0.0, 1.0)
    dist = np.hypot(*(a + u[:, None] * ab - q).T)
    i = int(np.argmin(dist))
    return i + float(u[i]), float(dist[i]), float(np.sqrt(l2[i]))


def measure_can_step(ts_s: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> dict | None:
    """The CAN tail and the measured CAN step of an ego track; None when it cannot be measured.

    Args: (T,) grid times [s], (T, 2) positions [m], (T,) yaw [rad], index-matched as in the
    pickle. Returns {"tail_start": first tail index, "step_s": CAN step [s], "estimates": [s, ...]}.
    """
    T = len(ts_s)
    d = np.diff(xy, axis=0)
    fwd = d[:, 0] * np.cos(yaw[:-1]) + d[:, 1] * np.sin(yaw[:-1])
    lo = max(1, T - 1 - TAIL_SEARCH_STEPS)
    back = np.flatnonzero(fwd[lo:] < -MIN_STEP_M) + lo
    if not len(back):
        return None
    n_can = int(back[-1]) + 1
    if n_can < 3 or fwd[n_can - 2] <= 0:
        return None  # not one backward step after forward driving: a reversing or standing ego
    est = []
    for k in range(n_can, T):
        s, dist, seg = _locate(xy[k], xy[:n_can])
        if dist <= MAX_LATERAL_M and seg >= MIN_STEP_M and 0 < s < n_can - 1:
            est.append((ts_s[k] - ts_s[0]) / s)
    if not est:
        return None
    step = float(np.median(est))
    if not STEP_RANGE_S[0] < step < STEP_RANGE_S[1]:
        return None
    return {"tail_start": n_can, "step_s": step, "estimates": [round(e, 6) for e in est]}


def realign(ts_s: np.ndarray, pos: np.ndarray, yaw: np.ndarray, m: dict) -> tuple[np.ndarray, np.ndarray,
                                                                                np.ndarray, dict]:
    """The ego on the grid: CAN poses at j x step, tail poses (agent clock) after the CAN stream ends.

    Args: (T,) grid times [s], (T, 3) positions [m], (T,) yaw [rad], :func:`measure_can_step`'s
    result. Returns (positions (T, 3), yaw (T,), from_tail (T,) bool, report).
    """
    n, step = m["tail_start"], m["step_s"]
    t_can = ts_s[0] + np.arange(n) * step
    late = np.flatnonzero(ts_s[n:] > t_can[-1]) + n
    t_src = np.r_[t_can, ts_s[late]]
    src = np.vstack([pos[:n], pos[late]])
    uyaw = np.unwrap(np.r_[yaw[:n], yaw[late]])
    out = np.column_stack([np.interp(ts_s, t_src, src[:, k]) for k in range(src.shape[1])])
    out_yaw = wrap_angle(np.interp(ts_s, t_src, uyaw))
    drift = np.hypot(*(pos[:n, :2] - out[:n, :2]).T)
    residual = np.hypot(*(pos[n:, :2] - out[n:, :2]).T)
    report = {"realigned": True, "can_step_s": round(step, 6), "skew_ms_per_step": round((step - 0.1) * 1e3, 3),
              "can_steps": int(n), "tail_frames": list(range(n, len(ts_s))),
              "offset_at_can_end_s": round(float(t_can[-1] - ts_s[n - 1]), 4),
              "drift_before_max_m": round(float(drift.max()), 3),
              "tail_residual_after_max_m": round(float(residual.max()), 3) if len(residual) else 0.0,
              "estimates_s": m["estimates"]}
    return out, out_yaw, ts_s > t_can[-1], report
