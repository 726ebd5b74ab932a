"""The episode route: the logged ego path, waypoints every 10 m of arc length plus the goal.

Next-waypoint rule (docs/format.md): project the ego rear axle onto the route polyline to
get its station s (arc length [m]); the next waypoint is the first waypoint whose station
exceeds ``s + WAYPOINT_MIN_AHEAD_M``, or the goal when none does.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.geometry.se2 import to_local, wrap_angle

WAYPOINT_FIELDS = ("wp_x_ego_m", "wp_y_ego_m", "wp_east_m", "wp_north_m", "wp_rel_yaw_rad")
"""The next-waypoint columns of :func:`waypoint_observation` (frames table, ``Observations.goal``)."""


def path_stations(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cumulative arc length [m] of a polyline, shape (N,), starting at 0."""
    seg = np.hypot(np.diff(x), np.diff(y))
    return np.concatenate([[0.0], np.cumsum(seg)])


def build_waypoints(x: np.ndarray, y: np.ndarray, yaw: np.ndarray,
                    spacing_m: float = C.WAYPOINT_SPACING_M) -> pd.DataFrame:
    """Route table (schema ``ROUTE``) for a logged path in episode-local metres.

    Waypoints sit at stations spacing, 2*spacing, ... strictly before the end; the
    last row is the goal (final pose, ``is_goal`` true).
    """
    st = path_stations(x, y)
    total = float(st[-1])
    stations = np.arange(spacing_m, total - 1e-6, spacing_m)
    wx = np.interp(stations, st, x)
    wy = np.interp(stations, st, y)
    # heading at a waypoint: direction of the path around it
    ahead = np.interp(np.minimum(stations + 0.5, total), st, x), np.interp(np.minimum(stations + 0.5, total), st, y)
    behind = np.interp(np.maximum(stations - 0.5, 0), st, x), np.interp(np.maximum(stations - 0.5, 0), st, y)
    wyaw = np.arctan2(ahead[1] - behind[1], ahead[0] - behind[0])
    n = len(stations)
    return pd.DataFrame({
        "waypoint_index": np.arange(n + 1, dtype=np.int32),
        "station_m": np.append(stations, total),
        "x_m": np.append(wx, x[-1]),
        "y_m": np.append(wy, y[-1]),
        "yaw_rad": np.append(wyaw, yaw[-1]),
        "is_goal": np.append(np.zeros(n, bool), True),
    })


def project_stations(px: np.ndarray, py: np.ndarray, x: np.ndarray, y: np.ndarray,
                     st: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Project points (P,) onto the polyline (N,). Returns (station [m], signed lateral offset [m], left +)."""
    st = path_stations(x, y) if st is None else st
    ax, ay = x[:-1], y[:-1]
    dx, dy = np.diff(x), np.diff(y)
    seg2 = np.maximum(dx * dx + dy * dy, 1e-12)
    qx = np.asarray(px, dtype=np.float64)[:, None] - ax[None]
    qy = np.asarray(py, dtype=np.float64)[:, None] - ay[None]
    t = np.clip((qx * dx + qy * dy) / seg2, 0.0, 1.0)
    ex, ey = qx - t * dx, qy - t * dy
    d2 = ex * ex + ey * ey
    k = np.argmin(d2, axis=1)
    rows = np.arange(len(k))
    seg_len = np.sqrt(seg2[k])
    station = st[k] + t[rows, k] * seg_len
    cross = dx[k] * qy[rows, k] - dy[k] * qx[rows, k]
    lateral = np.sign(cross) * np.sqrt(d2[rows, k])
    return station, lateral


def next_waypoints(stations_m: np.ndarray, waypoint_stations_m: np.ndarray,
                   n_waypoints: np.ndarray | int | None = None,
                   min_ahead_m: float = C.WAYPOINT_MIN_AHEAD_M) -> np.ndarray:
    """Index of the next waypoint for each ego station (the goal index when none is ahead).

    ``stations_m`` (K,); ``waypoint_stations_m`` (W,) one route, or (K, W) one padded route per
    station with ``n_waypoints`` (K,) valid entries. A waypoint ahead by ``min_ahead_m`` plus at most
    ``WAYPOINT_TIE_TOLERANCE_M`` counts as passed, so float noise never flips the tie.
    """
    s = np.asarray(stations_m, dtype=np.float64)
    w = np.asarray(waypoint_stations_m, dtype=np.float64)
    n = w.shape[-1] if n_waypoints is None else np.asarray(n_waypoints)
    passed = (w <= (s + min_ahead_m + C.WAYPOINT_TIE_TOLERANCE_M)[:, None]).sum(axis=-1)
    return np.minimum(passed, n - 1).astype(np.int32)


def waypoint_observation(ex, ey, eyaw, wx, wy, wyaw) -> dict[str, np.ndarray]:
    """``WAYPOINT_FIELDS`` for ego poses and their waypoints (all arrays (N,), episode-local)."""
    xe, ye = to_local(wx, wy, ex, ey, eyaw)
    return {
        "wp_x_ego_m": xe, "wp_y_ego_m": ye,
        "wp_east_m": np.asarray(wx) - ex, "wp_north_m": np.asarray(wy) - ey,
        "wp_rel_yaw_rad": wrap_angle(np.asarray(wyaw) - eyaw),
    }
