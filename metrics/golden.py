"""Golden conformance worlds: a straight two-lane road with hand-placed agents and signals.

The road runs along +x (episode-local metres). The eastbound lane ``lane-east`` is
centred on y = 0 (where the ego starts, heading east), the westbound lane ``lane-west``
on y = 3.5; the drivable area spans y in [-1.75, 5.25]. A golden case gives the logged
ego path, the agents and signals; the model under test follows its own path, turned
into actions by the exact inverse of the rollout model, so every expected outcome can
be checked by hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import shapely

from mdnex import constants as C
from mdnex.format.records import GlobalOrigin
from mdnex.metrics.config import MetricConfig
from mdnex.metrics.scene import Scene, scene_from_tables
from mdnex.sim.bicycle import RolloutModel, labels_from_path
from mdnex.sim.labels import build_ego_frames
from mdnex.sim.observation import Actions

LANE_WIDTH_M = 3.5
ROAD_X_M = (-60.0, 400.0)
VEHICLE = {"vehicle_length_m": C.DEFAULT_VEHICLE_LENGTH_M, "vehicle_width_m": C.DEFAULT_VEHICLE_WIDTH_M,
           "wheelbase_m": C.DEFAULT_WHEELBASE_M, "rear_axle_to_center_m": C.DEFAULT_REAR_AXLE_TO_CENTER_M}


def straight_road(speed_limit_mps: float | None = None) -> pd.DataFrame:
    """MAP rows (with a shapely ``geometry`` column) of the two-lane road."""
    x0, x1 = ROAD_X_M
    hw = LANE_WIDTH_M / 2
    rows = [
        ("da-0", "drivable_area", shapely.box(x0, -hw, x1, LANE_WIDTH_M + hw), None),
        ("lane-east", "lane_centerline", shapely.LineString([(x0, 0.0), (x1, 0.0)]), speed_limit_mps),
        ("lane-west", "lane_centerline", shapely.LineString([(x1, LANE_WIDTH_M), (x0, LANE_WIDTH_M)]),
         speed_limit_mps),
    ]
    df = pd.DataFrame(rows, columns=["element_id", "layer", "geometry", "speed_limit_mps"])
    df["geometry_wkb"] = shapely.to_wkb(df["geometry"].to_numpy())
    return df


def profile_path(speed_mps: np.ndarray, y_m: np.ndarray | float = 0.0, x0_m: float = 0.0) -> np.ndarray:
    """(T, 2) path at 10 Hz from a speed profile (T,) [m/s] and lateral positions [m]; x advances by v dt."""
    speed = np.asarray(speed_mps, dtype=np.float64)
    x = x0_m + np.concatenate([[0.0], np.cumsum(speed[1:] * C.DT_S)])
    y = np.broadcast_to(np.asarray(y_m, dtype=np.float64), x.shape)
    return np.column_stack([x, y])


def lane_change(x: np.ndarray, start_x_m: float, length_m: float, dy_m: float) -> np.ndarray:
    """Smooth (cosine) lateral offset [m] changing by dy over [start, start + length] of x."""
    u = np.clip((np.asarray(x) - start_x_m) / length_m, 0.0, 1.0)
    return dy_m * 0.5 * (1 - np.cos(np.pi * u))


def stop_profile(n: int, v0_mps: float, stop_at_s: float) -> np.ndarray:
    """Speed (n,) decelerating linearly from v0 to 0 at ``stop_at_s``, then stopped."""
    t = np.arange(n) * C.DT_S
    return np.maximum(v0_mps * (1 - t / stop_at_s), 0.0) if stop_at_s > 0 else np.zeros(n)


@dataclass(frozen=True)
class Agent:
    """A logged road user: box-centre path (T, 2) [m], heading [rad] per frame or constant."""

    track_id: str
    path: np.ndarray
    yaw_rad: np.ndarray | float = 0.0
    agent_class: str = "vehicle"
    length_m: float = 4.5
    width_m: float = 1.9


def _agents_table(agents: list[Agent], n: int) -> pd.DataFrame:
    rows = []
    for a in agents:
        yaw = np.broadcast_to(np.asarray(a.yaw_rad, dtype=np.float64), (n,))
        v = np.gradient(a.path, C.DT_S, axis=0) if n > 1 else np.zeros((n, 2))
        rows.append(pd.DataFrame({
            "frame_index": np.arange(n, dtype=np.int32), "track_id": a.track_id, "agent_class": a.agent_class,
            "x_m": a.path[:, 0], "y_m": a.path[:, 1], "yaw_rad": yaw, "length_m": a.length_m,
            "width_m": a.width_m, "vx_mps": v[:, 0], "vy_mps": v[:, 1], "valid": True}))
    return pd.concat(rows, ignore_index=True) if rows else None


def _frames(path: np.ndarray, model: RolloutModel) -> pd.DataFrame:
    n = len(path)
    ts = 1_700_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000
    yaw = _path_yaw(path)
    frames, _ = build_ego_frames(ts, path[:, 0], path[:, 1], np.zeros(n), yaw, GlobalOrigin(0.0, 0.0, 0.0, 0.0),
                                 VEHICLE["wheelbase_m"], model)
    frames["has_image"] = True
    return frames


def _path_yaw(path: np.ndarray) -> np.ndarray:
    d = np.diff(path, axis=0)
    moving = np.hypot(d[:, 0], d[:, 1]) > 1e-6
    yaw = np.zeros(len(path))
    h = np.arctan2(d[:, 1], d[:, 0])
    last = 0.0
    for i in range(len(d)):
        last = h[i] if moving[i] else last
        yaw[i + 1] = last
    yaw[0] = h[0] if len(d) and moving[0] else 0.0
    return yaw


def golden_scene(episode_id: str, logged_path: np.ndarray, cfg: MetricConfig, model: RolloutModel,
                 agents: list[Agent] = (), signals: pd.DataFrame | None = None,
                 speed_limit_mps: float | None = None, map_df: pd.DataFrame | None = None,
                 log_id: str | None = None, tags: tuple[str, ...] = ("golden",)) -> Scene:
    """A :class:`Scene` on the straight road for a logged ego path (T, 2) starting at (0, 0) heading east."""
    tables = golden_tables(episode_id, logged_path, model, agents, signals, speed_limit_mps, map_df, log_id, tags)
    return scene_from_tables(*tables, cfg)


def golden_tables(episode_id: str, logged_path: np.ndarray, model: RolloutModel, agents: list[Agent] = (),
                  signals: pd.DataFrame | None = None, speed_limit_mps: float | None = None,
                  map_df: pd.DataFrame | None = None, log_id: str | None = None,
                  tags: tuple[str, ...] = ("golden",)):
    """The episode tables behind :func:`golden_scene`: (meta, frames, agents, map, signals)."""
    frames = _frames(np.asarray(logged_path, dtype=np.float64), model)
    meta = {"episode_id": episode_id, "log_id": log_id or episode_id, "source": "nuscenes", "tags": tags, **VEHICLE}
    m = straight_road(speed_limit_mps) if map_df is None else map_df
    return meta, frames, _agents_table(list(agents), len(frames)), m, signals


def path_actions(path: np.ndarray, model: RolloutModel) -> np.ndarray:
    """(T, 2) steer_rad, speed_norm that make the rollout model follow ``path`` from its start at yaw 0."""
    lab = labels_from_path(path[:, 0], path[:, 1], float(_path_yaw(path)[0]), VEHICLE["wheelbase_m"], model)
    return np.column_stack([lab["steer_rad"], lab["speed_norm"]])


def scripted_policy(actions_per_episode: dict[str, np.ndarray]):
    """A policy for ``BatchRollout.run`` replaying per-episode (T, 2) action tables by frame."""
    def policy(sim, obs) -> Actions:
        a = np.stack([actions_per_episode[e][min(int(f), len(actions_per_episode[e]) - 1)]
                      for e, f in zip(obs.episode_ids, obs.frame_index)])
        return Actions(steer_rad=a[:, 0], speed_norm=a[:, 1])
    return policy
