"""Rear-axle kinematic bicycle: the rollout model of the benchmark, and its exact inverse.

State per vehicle: rear-axle position (x, y) [m], yaw [rad], speed v [m/s] (v >= 0).
Action per step: front-wheel angle ``steer_rad`` (left positive) and speed command
``speed_cmd_mps``. One step of ``dt_s``:

1. speed: ``v' = clip(v + clip(v_cmd - v, -decel*dt, accel*dt), 0, v_max)``; the command
   is reached after one step unless the acceleration limits bind (a documented 0.1 s lag);
2. path: an exact circular arc of length ``v' * dt`` and curvature
   ``tan(clip(steer, -max_steer, max_steer)) / wheelbase``, tangent to the current yaw.

:func:`labels_from_path` inverts this model on a logged path, so replaying its labels
through :func:`step` reproduces the logged positions (up to the limits and the
second difference of the path heading).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.errors import require_positive
from mdnex.geometry.se2 import wrap_angle


@dataclass(frozen=True)
class RolloutModel:
    """Rollout constants (loaded from the rules file; defaults equal rules v1)."""

    dt_s: float = 0.1
    max_steer_rad: float = 0.6          # front-wheel angle limit
    max_accel_mps2: float = 4.0
    max_decel_mps2: float = 8.0
    v_max_mps: float = 30.0             # normalised speed 1.0 maps to this

    def __post_init__(self) -> None:
        require_positive(self)


def step(x, y, yaw, v, steer_rad, speed_cmd_mps, wheelbase_m, model: RolloutModel):
    """Advance arrays of vehicles by one step. All inputs broadcast to (B,). Returns (x, y, yaw, v)."""
    dt = model.dt_s
    dv = np.clip(speed_cmd_mps - v, -model.max_decel_mps2 * dt, model.max_accel_mps2 * dt)
    v_next = np.clip(v + dv, 0.0, model.v_max_mps)
    ds = v_next * dt
    kappa = np.tan(np.clip(steer_rad, -model.max_steer_rad, model.max_steer_rad)) / wheelbase_m
    dpsi = kappa * ds
    small = np.abs(dpsi) < 1e-9
    safe_k = np.where(small, 1.0, kappa)
    fwd = np.where(small, ds, np.sin(dpsi) / safe_k)
    lat = np.where(small, 0.5 * ds * dpsi, (1.0 - np.cos(dpsi)) / safe_k)
    c, s = np.cos(yaw), np.sin(yaw)
    return x + c * fwd - s * lat, y + s * fwd + c * lat, wrap_angle(yaw + dpsi), v_next


CREEP_CHORD_M = 0.05
"""Chords shorter than this (0.5 m/s at 10 Hz) take their direction from the logged yaw:
position noise dominates their direction."""


def path_headings(x: np.ndarray, y: np.ndarray, yaw0: float, moving_eps_m: float = 1e-3,
                  yaw: np.ndarray | None = None):
    """Tangent heading at each path sample [rad], (N,), and the per-step chord data.

    H_0 = yaw0 (the logged start yaw, where the rollout starts); interior headings are the
    circular mean of the adjacent chord directions; the last is the last chord direction.
    Stationary or reversing chords inherit the previous heading; creeping chords
    (< ``CREEP_CHORD_M``) use the logged ``yaw`` (N,) when given.
    Returns (H, chord_len (N-1,), forward (N-1,) bool).
    """
    dx, dy = np.diff(x), np.diff(y)
    d = np.hypot(dx, dy)
    c = np.arctan2(dy, dx)
    if yaw is not None:
        creep = d < CREEP_CHORD_M
        c = np.where(creep, np.asarray(yaw, dtype=np.float64)[:-1], c)
    forward = d > moving_eps_m
    # forward-fill chord directions over stationary steps, seeded by yaw0
    prev = yaw0
    chords = np.empty_like(c)
    for i in range(len(c)):  # N <= a few hundred; sequential by nature
        if forward[i] and abs(wrap_angle(c[i] - prev)) > np.pi / 2:
            forward[i] = False  # reversing: not representable with v >= 0
        if forward[i]:
            prev = c[i]
        chords[i] = prev
    H = np.empty(len(x))
    H[0] = yaw0
    if len(c) > 1:
        H[1:-1] = chords[:-1] + 0.5 * wrap_angle(chords[1:] - chords[:-1])
    if len(c) >= 1:
        H[-1] = chords[-1]
    return wrap_angle(H), d, forward


def labels_from_path(x: np.ndarray, y: np.ndarray, yaw0: float, wheelbase_m: float,
                     model: RolloutModel, yaw: np.ndarray | None = None):
    """Expert labels that reproduce a logged rear-axle path under :func:`step`.

    Args: x, y (N,) episode-local rear-axle positions at ``model.dt_s``; yaw0 start yaw;
    yaw (N,) logged yaw, used for the direction of creeping steps.
    Returns dict of (N,) arrays: ``steer_rad``, ``speed_cmd_mps``, ``speed_norm``,
    ``path_yaw_rad`` (tangent heading) and ``reversing`` (bool). The last frame repeats
    the previous label.
    """
    n = len(x)
    if n < 2:
        z = np.zeros(n)
        return {"steer_rad": z, "speed_cmd_mps": z, "speed_norm": z, "path_yaw_rad": np.full(n, yaw0),
                "reversing": np.zeros(n, bool)}
    H, d, forward = path_headings(x, y, yaw0, yaw=yaw)
    dpsi = wrap_angle(H[1:] - H[:-1])
    half = 0.5 * dpsi
    arc = np.where(np.abs(half) < 1e-9, d, d * half / np.where(np.abs(half) < 1e-9, 1.0, np.sin(half)))
    arc = np.where(forward, arc, 0.0)
    kappa = np.where(arc > 1e-6, dpsi / np.maximum(arc, 1e-6), np.nan)
    steer = np.arctan(kappa * wheelbase_m)
    # hold the wheel where the vehicle does not move (no curvature is defined there)
    steer = _ffill(steer, 0.0)
    steer = np.clip(steer, -model.max_steer_rad, model.max_steer_rad)
    speed = arc / model.dt_s
    steer = np.append(steer, steer[-1])
    speed = np.append(speed, speed[-1])
    reversing = np.append(~forward & (d > 1e-3), False)
    return {
        "steer_rad": steer,
        "speed_cmd_mps": speed,
        "speed_norm": np.clip(speed / model.v_max_mps, 0.0, 1.0),
        "path_yaw_rad": H,
        "reversing": reversing,
    }


def replay(x0: float, y0: float, yaw0: float, v0: float, steer_rad: np.ndarray,
           speed_cmd_mps: np.ndarray, wheelbase_m: float, model: RolloutModel) -> np.ndarray:
    """Open-loop rollout of an action sequence (T,) from one start state. Returns (T+1, 4) x, y, yaw, v."""
    out = np.empty((len(steer_rad) + 1, 4))
    out[0] = x0, y0, yaw0, v0
    s = out[0].copy()
    for t in range(len(steer_rad)):
        s = np.array(step(s[0], s[1], s[2], s[3], steer_rad[t], speed_cmd_mps[t], wheelbase_m, model))
        out[t + 1] = s
    return out


def smooth_path(v: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Gaussian smoothing of a (N,) track with edge-reflecting padding (no phase shift)."""
    v = np.asarray(v, dtype=np.float64)
    if sigma_frames <= 0 or len(v) < 3:
        return v.copy()
    r = int(np.ceil(3 * sigma_frames))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_frames) ** 2)
    k /= k.sum()
    pad = min(r, len(v) - 1)
    padded = np.concatenate([2 * v[0] - v[pad:0:-1], v, 2 * v[-1] - v[-2:-pad - 2:-1]])
    out = np.convolve(padded, k, mode="same")[pad:pad + len(v)]
    if pad < r:  # very short tracks: fall back to the raw values
        return v.copy()
    return out


def _ffill(a: np.ndarray, first: float) -> np.ndarray:
    out = a.copy()
    if np.isnan(out[0]):
        out[0] = first
    idx = np.where(~np.isnan(out), np.arange(len(out)), 0)
    np.maximum.accumulate(idx, out=idx)
    return out[idx]
