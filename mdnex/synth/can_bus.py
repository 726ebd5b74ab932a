"""nuScenes CAN-bus expansion messages of a synthetic scene (``can_bus/scene-XXXX_<message>.json``).

Rates, fields and units follow the devkit's CAN-bus README: ``pose`` 50 Hz (global position,
ego-frame velocity/acceleration/rotation rate), ``steeranglefeedback`` 100 Hz (steering-wheel
angle [rad], left positive), ``vehicle_monitor`` 2 Hz (speed km/h, steering deg, yaw rate deg/s,
...), the derived ``route`` ([x, y] points of the planned route over the scene +- 50 m) and
``meta`` (count, rate, time span and value statistics per message type).
The steering-wheel angle is the front-wheel angle times :data:`STEERING_RATIO`.
"""

from __future__ import annotations

import numpy as np

from mdnex.synth.traffic import EgoTrack

STEERING_RATIO = 15.0
"""Steering-wheel angle / front-wheel angle of the synthetic vehicle (a project choice)."""
WHEEL_RADIUS_M = 0.303
TRACK_WIDTH_M = 1.51
POSE_HZ, STEER_HZ, MONITOR_HZ = 50, 100, 2
META_KEYS = {"pose": "POSE", "steeranglefeedback": "SteerAngleFeedback", "vehicle_monitor": "VEHICLE_MONITOR"}


def _sample(ego: EgoTrack, t_s: np.ndarray) -> dict:
    hi = ego.hi
    out = {k: np.interp(t_s, hi["t"], hi[k]) for k in ("x", "y", "v", "a", "steer", "yaw_rate")}
    out["yaw"] = np.interp(t_s, hi["t"], hi["yaw_u"])
    return out


def messages(ego: EgoTrack, t0_us: int, duration_s: float, signals: dict | None = None) -> dict:
    """All message lists of one scene. ``signals``: {"left": (T,) bool, "right": (T,) bool} at 10 Hz."""
    out = {}
    # pose: 50 Hz, first message a few ms after the scene start like the real logs
    # every value is sampled at its own message time (utime - t0)
    t = 0.003 + np.arange(0.0, duration_s - 0.003, 1.0 / POSE_HZ)
    p = _sample(ego, t)
    kappa_v2 = p["v"] * p["yaw_rate"]
    half = p["yaw"] / 2
    out["pose"] = [{
        "accel": [float(a), float(c), 9.81], "orientation": [float(np.cos(h)), 0.0, 0.0, float(np.sin(h))],
        "pos": [float(x), float(y), 0.0], "rotation_rate": [0.0, 0.0, float(w)],
        "utime": int(t0_us + round(ti * 1e6)), "vel": [float(v), 0.0, 0.0]}
        for ti, x, y, h, v, a, c, w in zip(t, p["x"], p["y"], half, p["v"], p["a"], kappa_v2, p["yaw_rate"])]
    t = 0.0015 + np.arange(0.0, duration_s - 0.0015, 1.0 / STEER_HZ)
    p = _sample(ego, t)
    out["steeranglefeedback"] = [{"utime": int(t0_us + round(ti * 1e6)), "value": float(sv * STEERING_RATIO)}
                                 for ti, sv in zip(t, p["steer"])]
    t = np.arange(0.48, duration_s, 1.0 / MONITOR_HZ)
    p = _sample(ego, t)
    sw_deg = np.degrees(p["steer"] * STEERING_RATIO)
    sw_speed = np.gradient(np.degrees(np.interp(t, ego.hi["t"], ego.hi["steer"]) * STEERING_RATIO), t) if len(t) > 1 \
        else np.zeros_like(t)
    rpm = p["v"] / (2 * np.pi * WHEEL_RADIUS_M) * 60.0
    d_rpm = p["yaw_rate"] * TRACK_WIDTH_M / 2 / (2 * np.pi * WHEEL_RADIUS_M) * 60.0
    brake = np.clip(np.round(np.maximum(-p["a"], 0.0) * 12.0), 0, 126).astype(int)
    throttle = np.clip(np.round(np.maximum(p["a"], 0.0) * 250.0 + (p["v"] > 0.5) * 40), 0, 1000).astype(int)
    sig = signals or {}
    k10 = np.clip(np.round(t / 0.1).astype(int), 0, len(ego.v) - 1)
    left = np.asarray(sig.get("left", np.zeros(len(ego.v), bool)))[k10]
    right = np.asarray(sig.get("right", np.zeros(len(ego.v), bool)))[k10]
    out["vehicle_monitor"] = [{
        "available_distance": 118, "battery_level": 88, "brake": int(b), "brake_switch": 2 if b > 0 else 1,
        "gear_position": 7, "left_signal": int(ls), "rear_left_rpm": round(float(r - dr), 4),
        "rear_right_rpm": round(float(r + dr), 4), "right_signal": int(rs), "steering": round(float(sd), 1),
        "steering_speed": float(ss), "throttle": int(th), "utime": int(t0_us + round(ti * 1e6)),
        "vehicle_speed": round(float(v * 3.6), 2), "yaw_rate": round(float(np.degrees(w)), 1)}
        for ti, b, ls, rs, r, dr, sd, ss, th, v, w in zip(
            t, brake, left, right, rpm, d_rpm, sw_deg, sw_speed, throttle, p["v"], p["yaw_rate"])]
    s = ego.path.s
    s0, s1 = max(0.0, ego.s[0] - 50.0), min(s[-1], ego.s[-1] + 50.0)
    st = np.arange(s0, s1, 1.0)
    x, y, _, _ = ego.path.at(st)
    out["route"] = [[round(float(a), 4), round(float(b), 4)] for a, b in zip(x, y)]
    out["meta"] = meta(out)
    return out


def _stats(values: np.ndarray) -> dict:
    values = np.asarray(values, float).ravel()
    d = np.diff(values) if len(values) > 1 else np.zeros(1)
    return {"max": float(values.max()), "max_diff": float(d.max()), "mean": float(values.mean()),
            "mean_diff": float(d.mean()), "min": float(values.min()), "min_diff": float(d.min()),
            "std": float(values.std()), "std_diff": float(d.std())}


def meta(msgs: dict) -> dict:
    """The derived ``meta`` message: per type count, rate [Hz], time span [s] and field statistics."""
    out = {}
    for name, key in META_KEYS.items():
        lst = msgs[name]
        ut = np.array([m["utime"] for m in lst], float)
        span = (ut[-1] - ut[0]) / 1e6 if len(ut) > 1 else 0.0
        fields = sorted(k for k in lst[0] if k != "utime")
        out[key] = {"message_count": len(lst), "message_freq": (len(lst) - 1) / span if span > 0 else 0.0,
                    "timespan": span,
                    # vector fields are summarised over all components together, like the real files
                    "var_stats": {f: _stats(np.array([m[f] for m in lst], float)) for f in fields}}
    return out
