"""Sensor noise levels measured on real data: nuScenes CAN bus, scene-0061 (``python -m bench sensors``).

The figures behind ``mdnex.sim.sensors.SensorModel`` (``MEASURED_SCENE_0061``). Files under
``MDNEX_REALDATA`` (default ``../shared/realdata``): ``nuscenes/can_bus/scene-0061_meta.json``
(per-message-type statistics, including ZOE_VEH_INFO at 100 Hz),
``nuscenes/can_bus/scene-0061_vehicle_monitor.json`` (2 Hz messages: vehicle speed, yaw rate,
rear wheel rpm) and the ScenarioNet conversion of the scene
(``scenarionet/nuscenes_0/sd_nuscenes_v1.0-mini_scene-0061.pkl``), whose ego positions and headings
are every 5th CAN ``pose`` message (the fused localisation, 10 Hz). The raw ``ms_imu``, ``pose`` and
``zoe_veh_info`` message files are not in the folder, so:

- **IMU yaw-rate noise**: vehicle_monitor ``yaw_rate`` [deg/s] against the yaw rate derived from the
  pose headings (interpolated to the message times): residual std and mean (the bias); plus the
  high-pass residual (the signal minus its centred 3-sample moving average, scaled by
  sqrt(3/2) to the white-noise std).
- **Accelerometer noise**: ZOE_VEH_INFO ``longitudinal_accel`` at 99 Hz: std of consecutive
  differences / sqrt(2) (white-noise std; the true acceleration barely changes in 10 ms); its bias:
  the field's mean minus the pose-derived mean acceleration over the same span.
- **Wheel-speed scale error**: vehicle_monitor ``vehicle_speed`` against the pose-derived speed,
  least-squares ratio - 1, and the residual std; the rear-wheel rpm give the effective wheel radius.
- **Pose jitter**: std of the second differences of the 10 Hz pose positions / sqrt(6) (white
  position noise; the last 3 steps of the conversion are interpolated keyframes and left out).

The MS_IMU / POSE ``var_stats`` of vector fields are flattened over components (their ``_diff``
figures cross component boundaries), so they are reported but not used. GNSS noise is not
measurable here (no raw GNSS in nuScenes CAN): ``SensorModel``'s GNSS figures are assumed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

REALDATA = Path(os.environ.get("MDNEX_REALDATA", Path(__file__).resolve().parents[2] / "shared" / "realdata"))
SCENE = "scene-0061"
TAIL = 3
"""Ego steps at the end of the ScenarioNet scene that are interpolated keyframes, not CAN poses."""


def _paths(root: Path) -> dict[str, Path]:
    can = root / "nuscenes" / "can_bus"
    return {"meta": can / f"{SCENE}_meta.json", "vehicle_monitor": can / f"{SCENE}_vehicle_monitor.json",
            "scenario": root / "scenarionet" / "nuscenes_0" / f"sd_nuscenes_v1.0-mini_{SCENE}.pkl"}


def measure(root: Path = REALDATA) -> dict:
    """The measured figures (floats), see the module docstring."""
    from mdnex.converters.scenarionet.unpickle import load

    p = _paths(root)
    meta = json.loads(p["meta"].read_text())
    vm = json.loads(p["vehicle_monitor"].read_text())
    sd = load(p["scenario"])
    st = sd["tracks"][sd["metadata"]["sdc_id"]]["state"]
    n = len(np.asarray(st["heading"]).reshape(-1)) - TAIL
    xy = np.asarray(st["position"], np.float64)[:n, :2]
    heading = np.unwrap(np.asarray(st["heading"], np.float64).reshape(-1)[:n])
    # pose times: the first CAN pose, then every 5th message (mean message interval from meta)
    pose_ut = meta["POSE"]["var_stats"]["utime"]
    dt = 5 * pose_ut["mean_diff"] * 1e-6
    t = pose_ut["min"] * 1e-6 + np.arange(n) * dt
    speed = np.hypot(*np.gradient(xy, dt, axis=0).T)
    yaw_rate = np.gradient(heading, dt)

    tv = np.array([m["utime"] for m in vm], np.float64) * 1e-6
    inside = (tv >= t[0]) & (tv <= t[-1])
    vm_speed = np.array([m["vehicle_speed"] for m in vm], np.float64)[inside] / 3.6
    vm_yaw = np.radians(np.array([m["yaw_rate"] for m in vm], np.float64))[inside]
    rpm = np.array([(m["rear_left_rpm"] + m["rear_right_rpm"]) / 2 for m in vm], np.float64)[inside]
    ref_speed, ref_yaw = np.interp(tv[inside], t, speed), np.interp(tv[inside], t, yaw_rate)

    yaw_res = vm_yaw - ref_yaw
    smooth = np.convolve(vm_yaw, np.ones(3) / 3, mode="valid")
    highpass = (vm_yaw[1:-1] - smooth) * np.sqrt(1.5)   # white noise: var(x - mean3) = 2/3 sigma^2
    ratio = float(vm_speed @ ref_speed / (ref_speed @ ref_speed))
    omega = rpm * 2 * np.pi / 60
    radius = float(vm_speed @ omega / (omega @ omega))

    zoe = meta["ZOE_VEH_INFO"]
    acc = zoe["var_stats"]["longitudinal_accel"]
    # pose-derived mean acceleration over the scene: (v_end - v_start) / span, from the smoothed speed ends
    v0, v1 = float(np.mean(speed[:5])), float(np.mean(speed[-5:]))
    mean_accel = (v1 - v0) / (t[-3] - t[2])
    d2 = np.diff(xy, 2, axis=0)
    jitter = d2.std(axis=0) / np.sqrt(6)
    imu = meta["MS_IMU"]["var_stats"]
    return {
        "scene": SCENE,
        "pose_steps_used": int(n),
        "vehicle_monitor_messages_used": int(inside.sum()),
        "imu_yaw_rate_white_radps": float(yaw_res.std()),
        "imu_yaw_rate_bias_radps": float(yaw_res.mean()),
        "imu_yaw_rate_highpass_radps": float(highpass.std()),
        "imu_accel_white_mps2": float(acc["std_diff"] / np.sqrt(2)),
        "imu_accel_bias_mps2": float(acc["mean"] - mean_accel),
        "imu_accel_rate_hz": float(zoe["message_freq"]),
        "wheel_speed_scale_error": ratio - 1.0,
        "wheel_speed_residual_mps": float((vm_speed - ratio * ref_speed).std()),
        "wheel_radius_m": radius,
        "pose_jitter_m": float(jitter.mean()),
        "pose_jitter_xy_m": [float(v) for v in jitter],
        "ms_imu_rotation_rate_std_diff_flattened": float(imu["rotation_rate"]["std_diff"]),
        "ms_imu_linear_accel_std_diff_flattened": float(imu["linear_accel"]["std_diff"]),
    }


def main() -> dict:
    from mdnex.sim.sensors import MEASURED_SCENE_0061, SENSOR_MODEL

    figures = measure(REALDATA)
    chosen = {k: getattr(SENSOR_MODEL, k) for k in ("imu_yaw_rate_white_radps", "imu_yaw_rate_bias_radps",
                                                    "imu_accel_white_mps2", "imu_accel_bias_mps2")}
    chosen["wheel_scale_error"] = SENSOR_MODEL.wheel_scale_error
    chosen["wheel_white_mps"] = SENSOR_MODEL.wheel_white_mps
    return {"realdata": str(REALDATA), "measured": figures, "recorded": MEASURED_SCENE_0061,
            "chosen": chosen,
            "assumed_gnss": {"white_m": SENSOR_MODEL.gnss_white_m, "bias_m": SENSOR_MODEL.gnss_bias_m,
                             "bias_tau_s": SENSOR_MODEL.gnss_bias_tau_s, "dropout": SENSOR_MODEL.gnss_dropout,
                             "canyon_white_m": SENSOR_MODEL.gnss_canyon_white_m,
                             "canyon_dropout": SENSOR_MODEL.gnss_canyon_dropout}}
