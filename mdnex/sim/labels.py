"""The ego frames table of an episode from its global pose track: the expert labels of every source.

Given global rear-axle poses at 10 Hz this derives the episode-local poses, velocity,
acceleration, yaw rate, the expert labels (inverse rollout model), the route and the
next-waypoint columns, so all sources label episodes the same way.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mdnex.format.records import GlobalOrigin
from mdnex.geometry.route import build_waypoints, next_waypoints, path_stations, project_stations, waypoint_observation
from mdnex.geometry.se2 import to_local, wrap_angle
from mdnex.sim.bicycle import RolloutModel, labels_from_path, smooth_path

LABEL_SMOOTHING_SIGMA_FRAMES = 2.0
"""Positions are smoothed (Gaussian, sigma in 10 Hz frames) before deriving the expert labels:
real logs jitter by ~0.1 m per step, which would ask for accelerations the rollout model
cannot produce. The smoothed path stays within centimetres of the log."""


def origin_of(gx: np.ndarray, gy: np.ndarray, gz: np.ndarray, gyaw: np.ndarray) -> GlobalOrigin:
    """The episode-local origin: the first ego pose."""
    return GlobalOrigin(float(gx[0]), float(gy[0]), float(gz[0]), float(gyaw[0]))


def build_ego_frames(timestamps_us: np.ndarray, gx: np.ndarray, gy: np.ndarray, gz: np.ndarray,
                     gyaw: np.ndarray, origin: GlobalOrigin, wheelbase_m: float,
                     model: RolloutModel) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Frames (ego columns) and route tables from a 10 Hz global rear-axle track.

    Args: arrays (N,) in the source frame [us, m, m, m, rad]. Returns (frames, route);
    ``model``: the rules' rollout model (``load_rules().rollout``). CAN, camera and interpolation
    columns are left for the converter to fill.
    """
    x, y = to_local(gx, gy, origin.x_m, origin.y_m, origin.yaw_rad)
    yaw = wrap_angle(np.asarray(gyaw) - origin.yaw_rad)
    dt = model.dt_s
    vx = np.gradient(x, dt) if len(x) > 1 else np.zeros(len(x))
    vy = np.gradient(y, dt) if len(y) > 1 else np.zeros(len(y))
    speed = np.hypot(vx, vy)
    accel = np.gradient(speed, dt) if len(x) > 1 else np.zeros(len(x))
    yaw_rate = np.gradient(np.unwrap(yaw), dt) if len(x) > 1 else np.zeros(len(x))
    xs, ys = smooth_path(x, LABEL_SMOOTHING_SIGMA_FRAMES), smooth_path(y, LABEL_SMOOTHING_SIGMA_FRAMES)
    # the rollout starts at the logged first pose; anchor the smoothed path there
    xs, ys = xs - xs[0] + x[0], ys - ys[0] + y[0]
    labels = labels_from_path(xs, ys, float(yaw[0]), wheelbase_m, model, yaw=yaw)

    route = build_waypoints(x, y, labels["path_yaw_rad"])
    st = path_stations(x, y)
    station, _ = project_stations(x, y, x, y, st)
    wi = next_waypoints(station, route["station_m"].to_numpy())
    wp = waypoint_observation(x, y, yaw, route["x_m"].to_numpy()[wi], route["y_m"].to_numpy()[wi],
                              route["yaw_rad"].to_numpy()[wi])
    frames = pd.DataFrame({
        "frame_index": np.arange(len(x), dtype=np.int32),
        "timestamp_us": np.asarray(timestamps_us, dtype=np.int64),
        "x_m": x, "y_m": y, "z_m": np.asarray(gz, float) - origin.z_m, "yaw_rad": yaw,
        "global_x_m": np.asarray(gx, float), "global_y_m": np.asarray(gy, float),
        "global_z_m": np.asarray(gz, float), "global_yaw_rad": np.asarray(gyaw, float),
        "vx_mps": vx, "vy_mps": vy, "speed_mps": speed, "accel_mps2": accel, "yaw_rate_radps": yaw_rate,
        "steer_rad": labels["steer_rad"], "speed_cmd_mps": labels["speed_cmd_mps"],
        "speed_norm": labels["speed_norm"],
        "waypoint_index": wi, **wp,
        "pose_interpolated": np.zeros(len(x), bool),
    })
    return frames, route
