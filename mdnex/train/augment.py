"""Recovery samples: the ego pose shifted off the logged path, with a corrective steering label.

Imitation of logged driving only ever sees the expert on its path; in closed loop a small
error moves the car off it, into states no sample covers. As in ChauffeurNet (Bansal et al.
2019), training samples are perturbed: the rear-axle pose moves by ``dy`` sideways and
``dyaw`` in heading, the BEV crop is cut again from the episode's region raster at the new
pose (with that frame's signal states) and the goal is recomputed in the new ego frame. The
camera stays the logged image (as in the closed-loop simulator, which replays log imagery).

Label: ``steer* = expert + pp(perturbed pose) - pp(logged pose)``, where ``pp`` is the
pure-pursuit wheel angle towards the logged path point one look-ahead ``clip(4 + 0.8 v, 4,
15)`` m ahead. Without a perturbation it equals the expert label exactly; with one it adds
the correction that brings the car back onto the logged path. Speed labels are unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.geometry.route import path_stations, waypoint_observation
from mdnex.geometry.se2 import to_local
from mdnex.raster.region import RegionRaster
from mdnex.sim.observation import GOAL_FIELDS
from mdnex.train.navigation import NavigationInputs, redraw_route_bit


@dataclass(frozen=True, eq=False)
class EpisodeGeometry:
    """What re-cropping and relabelling one episode needs (episode-local metres / radians)."""

    region: RegionRaster
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    station: np.ndarray
    waypoints: np.ndarray          # (W, 3) x, y, yaw of the route rows
    waypoint_index: np.ndarray     # (N,) next waypoint row per frame
    signal_states: tuple           # (N,) dict lane_id -> state, or None
    wheelbase_m: float
    navigation: NavigationInputs | None = None  # v2 inputs: goal and route layer from the navigation route


def load_geometry(ep, fr, navigation: NavigationInputs | None = None) -> EpisodeGeometry | None:
    """The geometry of an episode, or None when it has no region raster; ``navigation``: the v2 route
    inputs that replace the stored route in perturbed samples."""
    arrays = ep.region()
    if arrays is None:
        return None
    try:
        region = RegionRaster.from_arrays(arrays)
    except ValueError:
        return None
    x, y, yaw = (fr[c].to_numpy(float) for c in ("x_m", "y_m", "yaw_rad"))
    route = ep.route()
    states: list = [None] * len(fr)
    sig = ep.signals()
    if len(sig):
        for f, g in sig.groupby("frame_index"):
            if 0 <= int(f) < len(fr):
                states[int(f)] = dict(zip(g["lane_id"], g["state"]))
    wi = np.clip(fr["waypoint_index"].fillna(0).to_numpy(int), 0, max(len(route) - 1, 0))
    return EpisodeGeometry(region, x, y, yaw, path_stations(x, y), route[["x_m", "y_m", "yaw_rad"]].to_numpy(float),
                           wi, tuple(states), float(ep.vehicle.wheelbase_m), navigation)


def _pursuit_steer(g: EpisodeGeometry, f: int, px: float, py: float, pyaw: float, v: float,
                   max_steer: float) -> float:
    look = float(np.clip(4.0 + 0.8 * v, 4.0, 15.0))
    s = g.station[f] + look
    tx, ty = np.interp(s, g.station, g.x), np.interp(s, g.station, g.y)
    lx, ly = to_local(np.array([tx]), np.array([ty]), px, py, pyaw)
    d2 = float(lx[0] ** 2 + ly[0] ** 2)
    if d2 < 1e-6:
        return 0.0
    kappa = 2.0 * float(ly[0]) / d2
    return float(np.clip(np.arctan(kappa * g.wheelbase_m), -max_steer, max_steer))


def perturb(g: EpisodeGeometry, f: int, dy_m: float, dyaw_rad: float, speed_mps: float, expert_steer: float,
            max_steer: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Packed BEV crop (256, 256) uint16, goal (5,) and steering label at frame ``f`` shifted by (dy, dyaw)."""
    x, y, yaw = g.x[f], g.y[f], g.yaw[f]
    px, py, pyaw = x - np.sin(yaw) * dy_m, y + np.cos(yaw) * dy_m, yaw + dyaw_rad
    words = g.region.crop_words(px, py, pyaw, g.signal_states[f])
    if g.navigation is not None:  # the closed loop's inputs: the navigation route, not the logged one
        redraw_route_bit(words, g.navigation.route.xy, px, py, pyaw, g.region.resolution_mpp)
        goal = g.navigation.goal_at(f, px, py, pyaw)
    else:
        w = g.waypoints[g.waypoint_index[f]] if len(g.waypoints) else np.array([x, y, yaw])
        obs = waypoint_observation(np.array([px]), np.array([py]), np.array([pyaw]), np.array([w[0]]),
                                   np.array([w[1]]), np.array([w[2]]))
        goal = np.array([obs[k][0] for k in GOAL_FIELDS], np.float32)
    corr = _pursuit_steer(g, f, px, py, pyaw, speed_mps, max_steer) - _pursuit_steer(g, f, x, y, yaw, speed_mps,
                                                                                     max_steer)
    return words, goal, float(np.clip(expert_steer + corr, -max_steer, max_steer))
