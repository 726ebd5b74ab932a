"""Geometric route tracking shared by the classical baselines.

A :class:`DenseRoute` is the episode's route (waypoints every 10 m plus the goal,
episode-local ENU metres) densified by cubic Hermite curves that honour each
waypoint's heading, so tracking it follows the logged path through turns instead
of cutting the 10 m chords. :func:`pure_pursuit_steer` is Coulter's pure pursuit at
the rear axle (CMU-RI-TR-92-01); :func:`curvature_speed_limit` is the usual
lateral-acceleration speed cap with a braking look-ahead, ending at rest at the end of
the route (the destination).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mdnex.geometry.route import path_stations
from mdnex.geometry.se2 import wrap_angle


@dataclass(frozen=True)
class DenseRoute:
    """Route polyline sampled about every ``step_m``: x, y, yaw [rad], station [m], curvature [1/m], all (M,)."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    station: np.ndarray
    curvature: np.ndarray
    goal_station_m: float = np.inf
    """Station of the goal; samples beyond it extend the route straight on, for the look-ahead."""

    def __post_init__(self) -> None:
        n = len(self.x)
        if n < 2 or any(len(a) != n for a in (self.y, self.yaw, self.station, self.curvature)):
            raise ValueError("DenseRoute needs >= 2 samples and equal-length arrays")

    @property
    def length_m(self) -> float:
        """Route length to the goal [m]."""
        return float(min(self.goal_station_m, self.station[-1]))

    @classmethod
    def from_route(cls, route: pd.DataFrame, start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
                   step_m: float = 0.5, extend_m: float = 20.0) -> DenseRoute:
        """Densify a ROUTE table; the start pose (episode origin = first ego pose) is prepended
        and the route continues ``extend_m`` straight past the goal."""
        r = route.sort_values("waypoint_index")
        px = np.concatenate([[start_pose[0]], r["x_m"].to_numpy(float)])
        py = np.concatenate([[start_pose[1]], r["y_m"].to_numpy(float)])
        ph = np.concatenate([[start_pose[2]], r["yaw_rad"].to_numpy(float)])
        chord = np.hypot(np.diff(px), np.diff(py))
        keep = np.concatenate([[True], chord > 1e-3])  # a goal on top of the start adds nothing
        px, py, ph = px[keep], py[keep], ph[keep]
        if len(px) < 2:  # stationary route: a short stub along the start heading
            px = np.array([px[0], px[0] + np.cos(ph[0]) * step_m])
            py = np.array([py[0], py[0] + np.sin(ph[0]) * step_m])
            ph = np.array([ph[0], ph[0]])
        xs, ys = [px[:1]], [py[:1]]
        for i in range(len(px) - 1):  # a handful of segments per episode
            d = float(np.hypot(px[i + 1] - px[i], py[i + 1] - py[i]))
            n = max(2, int(np.ceil(d / step_m)) + 1)
            t = np.linspace(0.0, 1.0, n)[1:]
            h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
            h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
            xs.append(h00 * px[i] + h10 * d * np.cos(ph[i]) + h01 * px[i + 1] + h11 * d * np.cos(ph[i + 1]))
            ys.append(h00 * py[i] + h10 * d * np.sin(ph[i]) + h01 * py[i + 1] + h11 * d * np.sin(ph[i + 1]))
        goal_station = float(path_stations(np.concatenate(xs), np.concatenate(ys))[-1])
        ext = np.arange(1, int(extend_m / step_m) + 1) * step_m
        xs.append(px[-1] + ext * np.cos(ph[-1]))
        ys.append(py[-1] + ext * np.sin(ph[-1]))
        x, y = np.concatenate(xs), np.concatenate(ys)
        st = path_stations(x, y)
        yaw = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
        ds = np.maximum(np.gradient(st), 1e-6)
        kappa = np.gradient(yaw) / ds
        return cls(x=x, y=y, yaw=wrap_angle(yaw), station=st, curvature=kappa, goal_station_m=goal_station)

    def project(self, x: float, y: float, hint_station: float | None = None,
                window_m: float = 30.0) -> float:
        """Station [m] of the nearest route sample to (x, y); searched near ``hint_station`` when given."""
        if hint_station is None:
            lo, hi = 0, len(self.x)
        else:
            lo = int(np.searchsorted(self.station, hint_station - window_m))
            hi = int(np.searchsorted(self.station, hint_station + window_m)) + 1
        d2 = (self.x[lo:hi] - x) ** 2 + (self.y[lo:hi] - y) ** 2
        return float(self.station[lo + int(np.argmin(d2))])

    def point_at(self, station_m: float) -> tuple[float, float]:
        s = float(np.clip(station_m, 0.0, self.station[-1]))
        return float(np.interp(s, self.station, self.x)), float(np.interp(s, self.station, self.y))


def pure_pursuit_steer_array(x, y, yaw, target_x, target_y, wheelbase_m) -> np.ndarray:
    """Front-wheel angle [rad] that puts the rear axle on the arc through the target point (arrays, broadcast)."""
    dx, dy = np.subtract(target_x, x), np.subtract(target_y, y)
    ly = np.cos(yaw) * dy - np.sin(yaw) * dx
    ld2 = dx * dx + dy * dy
    # kappa = 2 sin(alpha) / l_d = 2 * ly / l_d^2
    return np.where(ld2 < 1e-6, 0.0, np.arctan(2.0 * np.asarray(wheelbase_m) * ly / np.maximum(ld2, 1e-6)))


def pure_pursuit_steer(x: float, y: float, yaw: float, target_x: float, target_y: float,
                       wheelbase_m: float) -> float:
    """:func:`pure_pursuit_steer_array` of one pose [rad]."""
    return float(pure_pursuit_steer_array(x, y, yaw, target_x, target_y, wheelbase_m))


def lookahead_array(speed_mps, base_m: float = 3.0, gain_s: float = 0.6, lo_m: float = 3.0,
                    hi_m: float = 15.0) -> np.ndarray:
    """Speed-scheduled pure-pursuit look-ahead distance [m] (arrays)."""
    return np.clip(base_m + gain_s * np.asarray(speed_mps, float), lo_m, hi_m)


def lookahead_m(speed_mps: float, base_m: float = 3.0, gain_s: float = 0.6,
                lo_m: float = 3.0, hi_m: float = 15.0) -> float:
    """Speed-scheduled pure-pursuit look-ahead distance [m]."""
    return float(lookahead_array(speed_mps, base_m, gain_s, lo_m, hi_m))


def curvature_speed_limit(route: DenseRoute, station_m: float, cruise_mps: float,
                          lat_accel_mps2: float = 2.5, decel_mps2: float = 2.5,
                          horizon_m: float = 60.0, stop_at_goal: bool = True) -> float:
    """Highest speed [m/s] that respects ``v^2 |kappa| <= a_lat`` ahead, braking at ``decel``,
    and (``stop_at_goal``) comes to rest at the end of the route."""
    cap = float(cruise_mps)
    if stop_at_goal:
        cap = min(cap, float(np.sqrt(2.0 * decel_mps2 * max(route.length_m - station_m, 0.0))))
    lo = int(np.searchsorted(route.station, station_m))
    hi = int(np.searchsorted(route.station, station_m + horizon_m)) + 1
    k = np.abs(route.curvature[lo:hi])
    if len(k) == 0:
        return cap
    v_curve = np.sqrt(lat_accel_mps2 / np.maximum(k, 1e-6))
    dist = np.maximum(route.station[lo:hi] - station_m, 0.0)
    v_allowed = np.sqrt(v_curve**2 + 2.0 * decel_mps2 * dist)
    return float(min(cap, np.min(v_allowed)))


def timed_speed_mps(route: DenseRoute, station_m: float, t_s: float, duration_s: float,
                    v_max_mps: float, arrive_before_s: float = 0.0) -> float:
    """Cruise target [m/s]: the mean speed that reaches the end of the route ``arrive_before_s``
    before the episode ends (the logged pace), recomputed every query (time keeping in closed loop)."""
    remaining_m = max(route.length_m - station_m, 0.0)
    remaining_s = max(float(duration_s) - arrive_before_s - float(t_s), 0.5)
    return float(np.clip(remaining_m / remaining_s, 0.0, 0.9 * v_max_mps))
