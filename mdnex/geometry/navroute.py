"""The navigation route of an episode: lane centrelines from start to goal, as a navigation stack gives it.

Rules v2 never hands a model the logged ego path. Instead the logged path is map-matched
once to the episode's lane graph (``map`` rows of layer ``lane_centerline`` and
``lane_connector``, linked by ``exit_ids``), and the route is built from the matched lanes'
centrelines only:

1. **Samples.** The logged rear-axle path up to the goal frame, one sample every
   ``sample_m`` of arc length (plus the start and the goal).
2. **Candidates.** For each sample, every lane whose centreline lies within
   ``max_distance_m`` and whose direction at the nearest point is within
   ``max_heading_rad`` of the path's direction.
3. **Viterbi.** The cheapest lane sequence over the samples: emission cost
   ``(d / sigma_m)^2``; a transition is free along the same lane (never backwards by more
   than 1 m) or into a successor lane (``exit_ids``, or a lane starting within 1 m of the end
   of the current one); a change into a parallel lane that is also a candidate at that
   sample costs ``lane_change_cost``; any other transition is impossible.
4. **Route.** The matched lanes' centrelines from the start's projection to the goal's
   projection, then the goal position itself (facing along its lane). A lane change is a straight transition of
   ``lane_change_m`` between the two centrelines, centred where the match switched lanes.

Matching fails when a sample has no candidate, no lane sequence is feasible, or the built
route strays more than ``max_route_offset_m`` from the logged path. The route is then the
**fallback**: the logged path decimated to ``fallback_spacing_m`` and smoothed (3-point
moving average, end points kept), and the episode is tagged ``route_fallback``.

Everything is in episode-local ENU metres. The route depends only on the lane sequence,
the start pose and the goal pose, so two logs that drive the same lanes to the same goal
get the same route however they move inside their lanes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import shapely

from mdnex import constants as C
from mdnex.errors import require_positive
from mdnex.geometry.route import path_stations, project_stations
from mdnex.geometry.se2 import wrap_angle

LANE_LAYERS = ("lane_centerline", "lane_connector")
ROUTE_FALLBACK_TAG = "route_fallback"


@dataclass(frozen=True)
class MatchConfig:
    """Map-matching parameters (rules v2 ``navigation`` section; docs/benchmark.md)."""

    sample_m: float = 2.0
    max_distance_m: float = 2.5
    max_heading_rad: float = float(np.deg2rad(50.0))
    sigma_m: float = 0.75
    lane_change_cost: float = 4.0
    lane_change_m: float = 12.0
    max_route_offset_m: float = 3.0
    fallback_spacing_m: float = 5.0

    def __post_init__(self) -> None:
        require_positive(self)


@dataclass(frozen=True)
class NavRoute:
    """A navigation route in episode-local metres.

    xy (R, 2): polyline from the start's projection to the goal pose; station (R,) arc
    length [m]; lane_ids: the matched lane sequence (empty for a fallback); fallback: the
    route is the smoothed logged path; reason: why matching failed (empty when it did not);
    goal_yaw_rad: heading of the goal [rad] (along its lane; the logged yaw for a fallback).
    """

    xy: np.ndarray
    station: np.ndarray
    lane_ids: tuple[str, ...] = ()
    fallback: bool = False
    reason: str = ""
    goal_yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.xy.ndim != 2 or self.xy.shape[1] != 2 or len(self.xy) < 2:
            raise ValueError("NavRoute.xy must be (R >= 2, 2)")
        if len(self.station) != len(self.xy):
            raise ValueError("NavRoute.station must match xy")

    @property
    def length_m(self) -> float:
        """Route length from start to goal [m] (L_opt of SPL)."""
        return float(self.station[-1])

    def waypoint_array(self, spacing_m: float = C.WAYPOINT_SPACING_M) -> np.ndarray:
        """(W, 4) station_m, x_m, y_m, yaw_rad: every ``spacing_m`` strictly before the goal, then the goal."""
        x, y, st = self.xy[:, 0], self.xy[:, 1], self.station
        total = self.length_m
        stations = np.arange(spacing_m, total - 1e-6, spacing_m)
        a, b = np.minimum(stations + 0.5, total), np.maximum(stations - 0.5, 0.0)
        yaw = np.arctan2(np.interp(a, st, y) - np.interp(b, st, y), np.interp(a, st, x) - np.interp(b, st, x))
        out = np.column_stack([stations, np.interp(stations, st, x), np.interp(stations, st, y), yaw])
        return np.vstack([out, [total, x[-1], y[-1], self.goal_yaw_rad]])

    def waypoints(self, spacing_m: float = C.WAYPOINT_SPACING_M) -> pd.DataFrame:
        """ROUTE-schema table of :meth:`waypoint_array` (``is_goal`` on the last row)."""
        w = self.waypoint_array(spacing_m)
        n = len(w)
        return pd.DataFrame({"waypoint_index": np.arange(n, dtype=np.int32), "station_m": w[:, 0],
                             "x_m": w[:, 1], "y_m": w[:, 2], "yaw_rad": w[:, 3], "is_goal": np.arange(n) == n - 1})


@dataclass(frozen=True)
class _Lanes:
    ids: tuple[str, ...]
    lines: np.ndarray          # (L,) shapely LineStrings
    length: np.ndarray         # (L,)
    successors: tuple[frozenset[int], ...]


def _lanes(map_df: pd.DataFrame | None) -> _Lanes | None:
    if map_df is None or not len(map_df) or "geometry" not in map_df.columns:
        return None
    df = map_df[map_df["layer"].isin(LANE_LAYERS)]
    geoms = df["geometry"].to_numpy()
    ok = np.array([g is not None and g.geom_type == "LineString" and g.length > 0.5 for g in geoms], bool)
    if not ok.any():
        return None
    df, geoms = df[ok], geoms[ok]
    ids = tuple(df["element_id"].astype(str))
    index = {e: i for i, e in enumerate(ids)}
    exits = df["exit_ids"] if "exit_ids" in df.columns else pd.Series([[]] * len(df))
    succ = []
    starts = shapely.points([g.coords[0] for g in geoms])
    ends = shapely.points([g.coords[-1] for g in geoms])
    for i, ex in enumerate(exits):
        s = {index[str(e)] for e in (ex if ex is not None else ()) if str(e) in index}
        # topology clipped away at the map crop: a lane starting where this one ends continues it
        near = np.nonzero(shapely.distance(ends[i], starts) < 1.0)[0]
        s.update(int(j) for j in near if j != i)
        succ.append(frozenset(s))
    return _Lanes(ids, geoms, shapely.length(geoms), tuple(succ))


def _heading_at(lines: np.ndarray, s: np.ndarray, length: np.ndarray) -> np.ndarray:
    a = shapely.line_interpolate_point(lines, np.minimum(s + 0.5, length))
    b = shapely.line_interpolate_point(lines, np.maximum(s - 0.5, 0.0))
    return np.arctan2(shapely.get_y(a) - shapely.get_y(b), shapely.get_x(a) - shapely.get_x(b))


def _samples(path_xy: np.ndarray, path_yaw: np.ndarray, sample_m: float):
    st = path_stations(path_xy[:, 0], path_xy[:, 1])
    total = float(st[-1])
    s = np.unique(np.concatenate([np.arange(0.0, total, sample_m), [total]]))
    x, y = np.interp(s, st, path_xy[:, 0]), np.interp(s, st, path_xy[:, 1])
    # direction of travel: the chord around each sample; the logged yaw where the path stands still
    a, b = np.minimum(s + 1.0, total), np.maximum(s - 1.0, 0.0)
    dx = np.interp(a, st, path_xy[:, 0]) - np.interp(b, st, path_xy[:, 0])
    dy = np.interp(a, st, path_xy[:, 1]) - np.interp(b, st, path_xy[:, 1])
    k = np.minimum(np.searchsorted(st, s), len(path_yaw) - 1)
    h = np.where(np.hypot(dx, dy) > 0.5, np.arctan2(dy, dx), path_yaw[k])
    return np.stack([x, y], axis=1), h


def _viterbi(cand: list[np.ndarray], cost: list[np.ndarray], lane_s: list[np.ndarray], lanes: _Lanes,
             cfg: MatchConfig) -> list[int] | None:
    """Cheapest candidate index per sample (None when no sequence is feasible)."""
    acc = cost[0].copy()
    back: list[np.ndarray] = []
    for k in range(1, len(cand)):
        prev, cur = cand[k - 1], cand[k]
        trans = np.full((len(prev), len(cur)), np.inf)
        for a, la in enumerate(prev):
            for b, lb in enumerate(cur):
                if la == lb:
                    if lane_s[k][b] >= lane_s[k - 1][a] - 1.0:
                        trans[a, b] = 0.0
                elif lb in lanes.successors[la]:
                    trans[a, b] = 0.0
                elif la in cur:  # a parallel lane at this sample: a lane change
                    trans[a, b] = cfg.lane_change_cost
        tot = acc[:, None] + trans
        back.append(np.argmin(tot, axis=0))
        acc = tot[back[-1], np.arange(len(cur))] + cost[k]
        if not np.isfinite(acc).any():
            return None
    j = int(np.argmin(acc))
    out = [j]
    for bk in reversed(back):
        j = int(bk[j])
        out.append(j)
    return out[::-1]


def _piece(line, s0: float, s1: float, step_m: float = 0.5) -> np.ndarray:
    s0, s1 = float(np.clip(s0, 0, line.length)), float(np.clip(s1, 0, line.length))
    if s1 <= s0:
        return np.zeros((0, 2))
    s = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / step_m)) + 1))
    return shapely.get_coordinates(shapely.line_interpolate_point(line, s))


def fallback_route(path_xy: np.ndarray, goal_yaw_rad: float, reason: str, cfg: MatchConfig) -> NavRoute:
    """The logged path decimated to ``fallback_spacing_m`` and smoothed (ends kept)."""
    st = path_stations(path_xy[:, 0], path_xy[:, 1])
    total = float(st[-1])
    if total < 1e-3:
        xy = np.vstack([path_xy[0], path_xy[0] + 0.01 * np.array([np.cos(goal_yaw_rad), np.sin(goal_yaw_rad)])])
        return NavRoute(xy, path_stations(xy[:, 0], xy[:, 1]), (), True, reason, goal_yaw_rad)
    s = np.unique(np.concatenate([np.arange(0.0, total, cfg.fallback_spacing_m), [total]]))
    xy = np.stack([np.interp(s, st, path_xy[:, 0]), np.interp(s, st, path_xy[:, 1])], axis=1)
    if len(xy) > 2:
        xy[1:-1] = (xy[:-2] + xy[1:-1] + xy[2:]) / 3.0
    return NavRoute(xy, path_stations(xy[:, 0], xy[:, 1]), (), True, reason, goal_yaw_rad)


def navigation_route(map_df: pd.DataFrame | None, path_xy: np.ndarray, path_yaw: np.ndarray,
                     cfg: MatchConfig = MatchConfig()) -> NavRoute:
    """Map-match the logged path (N, 2) with yaw (N,) up to the goal and build the route.

    ``map_df``: the episode's map table with a shapely ``geometry`` column. Never raises on
    bad geometry: a failed match is a fallback route with its reason.
    """
    path_xy = np.asarray(path_xy, np.float64)
    path_yaw = np.asarray(path_yaw, np.float64)
    goal_yaw = float(path_yaw[-1])
    lanes = _lanes(map_df)
    if lanes is None:
        return fallback_route(path_xy, goal_yaw, "no lane graph", cfg)
    pts, heading = _samples(path_xy, path_yaw, cfg.sample_m)
    points = shapely.points(pts)
    cand, cost, lane_s = [], [], []
    for k in range(len(points)):
        d = shapely.distance(lanes.lines, points[k])
        near = np.nonzero(d <= cfg.max_distance_m)[0]
        if len(near):
            s = shapely.line_locate_point(lanes.lines[near], points[k])
            h = _heading_at(lanes.lines[near], s, lanes.length[near])
            ok = np.abs(wrap_angle(h - heading[k])) <= cfg.max_heading_rad
            near, s = near[ok], s[ok]
        if not len(near):
            return fallback_route(path_xy, goal_yaw, f"no lane within {cfg.max_distance_m} m at "
                                                     f"({pts[k, 0]:.1f}, {pts[k, 1]:.1f})", cfg)
        cand.append(near)
        lane_s.append(s)
        cost.append((d[near] / cfg.sigma_m) ** 2)
    pick = _viterbi(cand, cost, lane_s, lanes, cfg)
    if pick is None:
        return fallback_route(path_xy, goal_yaw, "no connected lane sequence", cfg)
    seq = [int(cand[k][j]) for k, j in enumerate(pick)]
    sta = [float(lane_s[k][j]) for k, j in enumerate(pick)]
    # runs of one lane: (lane, first sample, last sample)
    runs: list[list[int]] = []
    for k, lane in enumerate(seq):
        if runs and runs[-1][0] == lane:
            runs[-1][2] = k
        else:
            runs.append([lane, k, k])
    half = 0.5 * cfg.lane_change_m
    pieces = []
    for r, (lane, k0, k1) in enumerate(runs):
        line = lanes.lines[lane]
        successor_in = r > 0 and lane in lanes.successors[runs[r - 1][0]]
        successor_out = r + 1 < len(runs) and runs[r + 1][0] in lanes.successors[lane]
        s0 = sta[k0] if r == 0 else (0.0 if successor_in else sta[k0] + half)
        s1 = sta[k1] if r == len(runs) - 1 else (float(lanes.length[lane]) if successor_out else sta[k1] - half)
        pieces.append(_piece(line, s0, s1))
    if not any(len(p) for p in pieces):  # start and goal project to one point: a stub along the lane
        line = lanes.lines[runs[0][0]]
        pieces = [_piece(line, sta[0] - 0.5, sta[0] + 1e-3)]
    xy = np.vstack([p for p in pieces if len(p)] + [path_xy[-1:]])
    keep = np.ones(len(xy), bool)
    keep[1:] = np.hypot(*np.diff(xy, axis=0).T) > 1e-3
    xy = xy[keep]
    if len(xy) > 2:  # 2 cm simplification: straight lanes keep their ends only (cheap projection per step)
        xy = shapely.get_coordinates(shapely.simplify(shapely.linestrings(xy), 0.02))
    lane_ids = tuple(lanes.ids[r[0]] for r in runs)
    if len(xy) < 2:
        return fallback_route(path_xy, goal_yaw, "matched route is degenerate", cfg)
    st = path_stations(xy[:, 0], xy[:, 1])
    _, lat = project_stations(path_xy[:, 0], path_xy[:, 1], xy[:, 0], xy[:, 1], st)
    worst = float(np.max(np.abs(lat)))
    if worst > cfg.max_route_offset_m:
        return fallback_route(path_xy, goal_yaw, f"matched route strays {worst:.1f} m from the log", cfg)
    # the goal faces along its lane, as a navigation goal does (not the logged yaw)
    last = runs[-1][0]
    lane_yaw = float(_heading_at(lanes.lines[last:last + 1], np.array([sta[-1]]), lanes.length[last:last + 1])[0])
    return NavRoute(xy, st, lane_ids, False, "", lane_yaw)
