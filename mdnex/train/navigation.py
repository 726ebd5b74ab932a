"""Training inputs that match what the closed loop gives: the navigation route, not the log.

Under rules v2 the simulator gives a model the next waypoint of the navigation route (map-
matched lanes, :mod:`mdnex.geometry.navroute`) and draws that route, not the logged path, into
the BEV ``route`` layer. A model trained on the stored (logged) route inputs learns from a
route that follows the log exactly and meets another one in closed loop. This module
computes the v2 inputs at the logged (or perturbed) poses, with the simulator's own functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex import constants as C
from mdnex.geometry.navroute import NavRoute, navigation_route
from mdnex.geometry.route import next_waypoints, project_stations, waypoint_observation
from mdnex.metrics.config import ROUTE_NAVIGATION, MetricConfig
from mdnex.metrics.scene import goal_frame_of
from mdnex.raster.region import draw_route_layer
from mdnex.sim.observation import GOAL_FIELDS

ROUTE_BIT = np.uint16(1 << C.BEV_LAYERS.index("route"))
"""The ``route`` layer's bit in a packed BEV word."""


@dataclass(frozen=True)
class NavigationInputs:
    """The rules-v2 route of one episode and its next waypoint at each logged frame.

    route: the navigation route (episode-local metres); waypoints (W, 4) station_m, x_m, y_m,
    yaw_rad; waypoint_index (N,) the next waypoint at each logged frame; goal (N, 5) float32
    ``GOAL_FIELDS`` at the logged poses.
    """

    route: NavRoute
    waypoints: np.ndarray
    waypoint_index: np.ndarray
    goal: np.ndarray

    def goal_at(self, f: int, x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
        """(5,) float32 next-waypoint columns of frame ``f``'s waypoint seen from the pose (x, y, yaw)."""
        w = self.waypoints[self.waypoint_index[f]]
        return _goal_columns(np.array([x_m]), np.array([y_m]), np.array([yaw_rad]), w[None])[0]


def _goal_columns(x, y, yaw, w: np.ndarray) -> np.ndarray:
    cols = waypoint_observation(x, y, yaw, w[:, 1], w[:, 2], w[:, 3])
    return np.stack([cols[c] for c in GOAL_FIELDS], axis=1).astype(np.float32)


def navigation_inputs(ep, frames, cfg: MetricConfig) -> NavigationInputs | None:
    """The v2 inputs of episode ``ep`` at its logged frames (x_m, y_m, yaw_rad); None under rules
    that give the logged route (v1)."""
    if cfg.route_source != ROUTE_NAVIGATION:
        return None
    x, y, yaw = (frames[c].to_numpy(np.float64) for c in ("x_m", "y_m", "yaw_rad"))
    gf = goal_frame_of(len(x), cfg)
    nav = navigation_route(ep.map_geometries(), np.c_[x, y][: gf + 1], yaw[: gf + 1], cfg.match)
    wp = nav.waypoint_array()
    station = project_stations(x, y, nav.xy[:, 0], nav.xy[:, 1], nav.station)[0]
    j = next_waypoints(station, wp[:, 0])
    return NavigationInputs(nav, wp, j, _goal_columns(x, y, yaw, wp[j]))


def redraw_route_bit(words: np.ndarray, route_xy: np.ndarray, x_m: float, y_m: float, yaw_rad: float,
                     resolution_mpp: float = C.BEV_RESOLUTION_MPP) -> None:
    """Replace the route bit of one packed crop (256, 256) uint16, in place, by ``route_xy`` (R, 2)
    drawn at the pose, as the simulator does for its closed-loop crops."""
    layer = np.zeros(words.shape, np.uint8)
    draw_route_layer(layer, route_xy, x_m, y_m, yaw_rad, resolution_mpp)
    words &= ~ROUTE_BIT
    words |= np.where(layer > 0, ROUTE_BIT, np.uint16(0))
