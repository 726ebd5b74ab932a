"""Driving paths through the lane graph: concatenated lanes, stop events, speed profiles.

A :class:`DrivePath` is what one vehicle follows for a whole simulation: a polyline (P, 2) in
map coordinates with stations ``s`` [m], tangent heading [rad], signed curvature [1/m], a
speed-limit profile [m/s] that already brakes ahead of curves, the signal stop lines on it and
the crosswalk intervals it crosses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.synth import geom
from mdnex.synth.world import CROSSWALK_DEPTH_M, STOP_GAP_M, Town

LAT_ACCEL_MPS2 = 2.0        # comfortable lateral acceleration in curves
PROFILE_DECEL_MPS2 = 1.5    # braking used to anticipate curves
LANE_CHANGE_M = 35.0


@dataclass(frozen=True)
class LaneChange:
    """A planned lane change on one road: from lane ``src`` to ``dst`` starting at path station ``s_start``."""

    src: int
    dst: int
    s_start: float
    length_m: float = LANE_CHANGE_M

    def __post_init__(self) -> None:
        if self.length_m <= 5 or self.s_start < 0:
            raise ValueError("lane change needs a positive length and start")


@dataclass(frozen=True)
class DrivePath:
    xy: np.ndarray          # (P, 2)
    s: np.ndarray           # (P,)
    heading: np.ndarray     # (P,) rad
    kappa: np.ndarray       # (P,) 1/m, left positive
    vlim: np.ndarray        # (P,) m/s
    stops: tuple            # ((s_stop, junction, approach), ...) signal stop lines, front bumper reference
    crosswalks: tuple       # ((s0, s1, crosswalk), ...)
    lanes: tuple            # ((lane_id, s_begin, s_end), ...) in travel order
    changes: tuple          # ((s0, s1, "left"|"right"), ...) lane-change intervals

    def __post_init__(self) -> None:
        if len(self.xy) != len(self.s) or len(self.xy) < 2:
            raise ValueError("DrivePath arrays must align")

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def at(self, s_query):
        """(x, y, heading, kappa) at stations ``s_query`` (clamped to the path)."""
        sq = np.clip(np.asarray(s_query, float), 0.0, self.s[-1])
        x = np.interp(sq, self.s, self.xy[:, 0])
        y = np.interp(sq, self.s, self.xy[:, 1])
        h = np.interp(sq, self.s, np.unwrap(self.heading))
        k = np.interp(sq, self.s, self.kappa)
        return x, y, h, k


def random_lane_walk(town: Town, start_lane: int, length_m: float, rng: np.random.Generator,
                     first_turn: str | None = None) -> list[int]:
    """Lane ids from ``start_lane`` following random successors until ``length_m`` is covered."""
    seq = [start_lane]
    total = town.lanes[start_lane].length_m
    while total < length_m:
        succ = town.lanes[seq[-1]].succ
        if not succ:
            break
        if first_turn is not None:
            pick = [c for c in succ if town.lanes[c].turn == first_turn]
            first_turn = None if pick else first_turn
            nxt = pick[0] if pick else succ[int(rng.integers(len(succ)))]
        else:
            nxt = succ[int(rng.integers(len(succ)))]
        seq.append(nxt)
        total += town.lanes[nxt].length_m
    return seq


def build_path(town: Town, lanes: list[int], changes: dict[int, LaneChange] | None = None,
               smooth_sigma_m: float = 0.0, step_m: float = 0.5, vmax_mps: float | None = None) -> DrivePath:
    """Concatenate lanes into a path; ``changes[i]`` replaces lane ``lanes[i]`` by a blend into its neighbour.

    With a change at position i the path follows ``lanes[i]`` (= src) until the change start,
    blends laterally (quintic smoothstep) into ``dst`` and continues on ``dst``; ``lanes[i+1]``
    must then be a successor of ``dst``. Smoothing (Gaussian, sigma in metres) makes the
    curvature continuous, which the ego needs for smooth steering.
    """
    changes = changes or {}
    pts, lane_spans, change_spans, speed_pts = [], [], [], []
    s_acc = 0.0
    for i, lid in enumerate(lanes):
        lane = town.lanes[lid]
        xy = lane.xy
        lc = changes.get(i)
        if lc is not None:
            dst = town.lanes[lc.dst]
            n = min(len(xy), len(dst.xy))
            ls = lane.s[:n]
            w = np.clip((ls - (lc.s_start - s_acc)) / lc.length_m, 0.0, 1.0)
            w = w ** 3 * (10 - 15 * w + 6 * w * w)
            xy = (1 - w)[:, None] * xy[:n] + w[:, None] * dst.xy[:n]
            side = "left" if dst.id == lane.left else "right"
            change_spans.append((lc.s_start, lc.s_start + lc.length_m, side))
        if pts:
            xy = xy[1:]
        seg_len = float(geom.arc_length(np.concatenate([pts[-1][-1:], xy]) if pts else xy)[-1])
        lane_spans.append((lid, s_acc, s_acc + seg_len))
        s_acc += seg_len
        pts.append(xy)
        speed_pts.append(np.full(len(xy), lane.speed_limit_mps))
    raw = np.concatenate(pts)
    vl_raw = np.concatenate(speed_pts)
    s_raw = geom.arc_length(raw)
    keep = np.concatenate([[True], np.diff(s_raw) > 1e-6])
    raw, vl_raw, s_raw = raw[keep], vl_raw[keep], s_raw[keep]
    # fixed-step stations: a path rebuilt with a different tail keeps an identical head
    st = np.append(np.arange(0.0, s_raw[-1] - 0.25 * step_m, step_m), s_raw[-1])
    xy = geom.interp_xy(st, s_raw, raw)
    s = geom.arc_length(xy)
    # stations of the resampled path differ from the raw ones by < 1e-3 relative; map via raw stations
    vl = np.interp(s * s_raw[-1] / max(s[-1], 1e-9), s_raw, vl_raw)
    if smooth_sigma_m > 0:
        xy = geom.smooth(xy, smooth_sigma_m / step_m)
        s = geom.arc_length(xy)
    scale = s[-1] / max(s_acc, 1e-9)
    kappa = geom.curvature(xy)
    if smooth_sigma_m <= 0:
        # raw lane joints produce spikes; a light filter gives a usable speed profile
        kappa = np.convolve(kappa, np.ones(5) / 5, "same")
    vlim = np.minimum(vl, np.sqrt(LAT_ACCEL_MPS2 / np.maximum(np.abs(kappa), 1e-4)))
    if vmax_mps is not None:
        vlim = np.minimum(vlim, vmax_mps)
    # anticipate: v(s)^2 <= min_{j>=i} vlim_j^2 + 2 b (s_j - s_i)
    q = vlim ** 2 + 2 * PROFILE_DECEL_MPS2 * s
    vlim = np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 2 * PROFILE_DECEL_MPS2 * s, 0.0))
    stops, cws = [], []
    for lid, s0, _s1 in lane_spans:
        lane = town.lanes[lid]
        if lane.junction >= 0 and lane.approach >= 0:
            stops.append((s0 * scale - CROSSWALK_DEPTH_M - STOP_GAP_M, lane.junction, lane.approach))
        for c0, c1, cw in town.lane_crosswalks.get(lid, ()):
            cws.append(((s0 + c0) * scale, (s0 + c1) * scale, cw))
    return DrivePath(xy=xy, s=s, heading=geom.headings(xy), kappa=kappa, vlim=vlim, stops=tuple(stops),
                     crosswalks=tuple(sorted(set(cws))),
                     lanes=tuple((lid, a * scale, b * scale) for lid, a, b in lane_spans),
                     changes=tuple((a * scale, b * scale, d) for a, b, d in change_spans))


def plan_ego_route(town: Town, start_lane: int, length_m: float, rng: np.random.Generator):
    """Lane sequence and lane changes for the ego: random turns, the lane each turn needs."""
    lanes = [start_lane]
    changes: dict[int, LaneChange] = {}
    s_acc = 0.0
    first = True
    while s_acc < length_m:
        cur = town.lanes[lanes[-1]]
        succ = cur.succ
        if not succ:
            break
        if town.lanes[succ[0]].junction < 0:    # bend joint: just continue
            s_acc += cur.length_m
            lanes.append(succ[0])
            first = False
            continue
        road = town.roads[cur.road]
        group = road.fwd_lanes if cur.forward else road.bwd_lanes
        options = [(town.lanes[c].turn, g, c) for g in group for c in town.lanes[g].succ]
        turns = sorted({t for t, _, _ in options})
        weights = np.array([{"straight": 0.4, "left": 0.3, "right": 0.3}[t] for t in turns])
        turn = turns[int(rng.choice(len(turns), p=weights / weights.sum()))]
        own = [c for t, g, c in options if t == turn and g == cur.id]
        other = [(g, c) for t, g, c in options if t == turn and g != cur.id]
        lc_start = s_acc + (12.0 if not first else 45.0)
        room = lc_start + LANE_CHANGE_M <= s_acc + cur.length_m - 30.0
        discretionary = own and other and room and rng.random() < 0.3
        if (not own or discretionary) and other and room:
            g, c = other[0]
            changes[len(lanes) - 1] = LaneChange(src=cur.id, dst=g, s_start=lc_start)
        elif not own:
            pick = [c for t, g, c in options if g == cur.id]
            c = pick[int(rng.integers(len(pick)))]
        else:
            c = own[int(rng.integers(len(own)))]
        s_acc += cur.length_m
        lanes.append(c)
        conn = town.lanes[c]
        s_acc += conn.length_m
        lanes.append(conn.succ[0])
        first = False
    return lanes, changes


class PathBank:
    """All movers' paths padded into one array for vectorised look-ups by station."""

    def __init__(self, paths):
        self.n_max = max(len(p.s) for p in paths) + 2000
        n = len(paths)
        self.xy = np.zeros((n, self.n_max, 2))
        self.h = np.zeros((n, self.n_max))
        self.vl = np.zeros((n, self.n_max))
        self.step = np.zeros(n)
        self.last = np.zeros(n, int)
        for i, p in enumerate(paths):
            self.replace(i, p)

    def replace(self, i, p: DrivePath) -> None:
        m = min(len(p.s), self.n_max)
        self.xy[i, :m] = p.xy[:m]
        self.xy[i, m:] = p.xy[m - 1]
        hu = np.unwrap(p.heading)
        self.h[i, :m] = hu[:m]
        self.h[i, m:] = hu[m - 1]
        self.vl[i, :m] = p.vlim[:m]
        self.vl[i, m:] = 0.0
        self.step[i] = p.s[1] - p.s[0]
        self.last[i] = m - 1

    def _idx(self, sq):
        f = sq / self.step[:, None]
        i0 = np.clip(np.floor(f).astype(int), 0, self.last[:, None])
        i1 = np.minimum(i0 + 1, self.last[:, None])
        w = np.clip(f - i0, 0.0, 1.0)
        return i0, i1, w

    def gather(self, sq):
        """(x, y, heading) at stations sq (V, K); paths are evenly sampled, so this is an index lerp."""
        i0, i1, w = self._idx(sq)
        r = np.arange(len(self.step))[:, None]
        x = self.xy[r, i0, 0] * (1 - w) + self.xy[r, i1, 0] * w
        y = self.xy[r, i0, 1] * (1 - w) + self.xy[r, i1, 1] * w
        h = self.h[r, i0] * (1 - w) + self.h[r, i1] * w
        return x, y, h

    def vlim_at(self, s):
        i0, i1, w = self._idx(s[:, None])
        r = np.arange(len(self.step))[:, None]
        return (self.vl[r, i0] * (1 - w) + self.vl[r, i1] * w)[:, 0]
