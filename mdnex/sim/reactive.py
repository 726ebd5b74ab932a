"""Reactive agents (nuPlan's closed-loop-reactive semantics): logged paths, IDM speeds.

In ``reactive`` mode every vehicle (rules ``vehicle_classes``) that is logged at frame 0
and moves along a logged path keeps that path, but its speed along it follows the
Intelligent Driver Model (Treiber, Hennecke, Helbing 2000) with the nearest agent **or
the ego** ahead as its leader. Pedestrians, cyclists, objects, vehicles that appear later
and vehicles without a path (fewer than 2 logged poses, or under 1 m of travel) replay
their logs; :attr:`ReactiveAgents.replayed` counts them.

IDM: ``a = a_max [1 - (v / v0)^delta - (s* / s)^2]``, ``s* = s0 + v T + v dv / (2 sqrt(a_max b))``
with gap ``s`` [m] bumper to bumper and ``dv`` the closing speed [m/s]; ``v0`` is the
agent's logged maximum speed (at least 1 m/s). A leader is a box whose centre lies ahead of
the agent within ``LOOKAHEAD_M`` and within ``LATERAL_M`` of its heading line. The update
is vectorised over the batch (B, A); the leader search sweeps the candidates along x
(:meth:`ReactiveAgents._leaders`), so its cost grows with the agents near each agent, not with A^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from mdnex.errors import require_positive


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters (SI units); the values are nuPlan's IDM planner defaults where it has them."""

    accel_max_mps2: float = 1.0
    decel_comfort_mps2: float = 3.0
    decel_max_mps2: float = 8.0
    min_gap_m: float = 2.0
    headway_s: float = 1.5
    delta: float = 4.0

    def __post_init__(self) -> None:
        require_positive(self)


class AgentMode(StrEnum):
    """``mdnex evaluate --agents``: agents replay their logs, or vehicles react (IDM)."""

    LOG = "log"
    REACTIVE = "reactive"


AGENT_MODES = tuple(m.value for m in AgentMode)
"""The values of :class:`AgentMode`, in order (``click.Choice`` matches an Enum choice by its name)."""

LOOKAHEAD_M = 50.0
LATERAL_M = 1.5
_SWEEP_MARGIN_M = 0.25
"""Widening of the leader sweep's windows [m]: covers the float32 rounding of the exact test (about 1e-3 m
at 10 km from the episode origin)."""


def idm_accel(v: np.ndarray, v0: np.ndarray, gap_m: np.ndarray, dv: np.ndarray, p: IDMParams) -> np.ndarray:
    """IDM acceleration [m/s^2] for speeds v, desired speeds v0, gaps (inf = free road), closing speeds dv."""
    s_star = p.min_gap_m + np.maximum(0.0, v * p.headway_s + v * dv / (2.0 * np.sqrt(p.accel_max_mps2
                                                                                     * p.decel_comfort_mps2)))
    free = 1.0 - (v / np.maximum(v0, 1e-3)) ** p.delta
    inter = np.where(np.isfinite(gap_m), (s_star / np.maximum(gap_m, 0.1)) ** 2, 0.0)
    return np.clip(p.accel_max_mps2 * (free - inter), -p.decel_max_mps2, p.accel_max_mps2)


class ReactiveAgents:
    """IDM speed control of the reactive vehicles of a batch; writes their boxes into the rule arrays.

    ``boxes`` (B, T, A, 5) float32 centre x, y, yaw, length, width; ``speed`` (B, T, A);
    ``valid`` (B, T, A); ``vehicle`` (B, A) bool: agents of a vehicle class. The arrays are the
    rule checker's and are updated in place, frame by frame, as the rollout advances.
    """

    def __init__(self, boxes: np.ndarray, speed: np.ndarray, valid: np.ndarray, vehicle: np.ndarray,
                 dt_s: float, params: IDMParams = IDMParams()):
        self.boxes, self.speed, self.valid, self.p, self.dt = boxes, speed, valid, params, dt_s
        b, t, a = valid.shape
        paths = np.zeros((b, a, t, 2))
        stations = np.full((b, a, t), np.inf)
        v0 = np.ones((b, a))
        ok = vehicle & valid[:, 0]
        # every candidate's logged path at once (N, T): its valid frames first, in time order, padded with
        # the last valid pose; stations by one cumsum along time (the sum path_stations does, prefix by prefix)
        ii, jj = np.nonzero(ok)
        if len(ii):
            vm = valid[ii, :, jj]                                                      # (N, T)
            n = vm.sum(axis=1)
            order = np.argsort(~vm, axis=1, kind="stable")
            xy = boxes[ii[:, None], order, jj[:, None], :2].astype(np.float64)          # (N, T, 2)
            filled = np.arange(t)[None, :] < n[:, None]
            last = xy[np.arange(len(ii)), np.maximum(n - 1, 0)]
            xy = np.where(filled[..., None], xy, last[:, None, :])
            seg = np.hypot(np.diff(xy[..., 0], axis=1), np.diff(xy[..., 1], axis=1))
            st = np.concatenate([np.zeros((len(ii), 1)), np.cumsum(seg, axis=1)], axis=1)
            good = (n >= 2) & (st[np.arange(len(ii)), np.maximum(n - 1, 0)] >= 1.0)
            ok[ii[~good], jj[~good]] = False
            ii, jj, xy, st, vm, filled = ii[good], jj[good], xy[good], st[good], vm[good], filled[good]
            paths[ii, jj] = xy
            stations[ii, jj] = np.where(filled, st, np.inf)
            sp = speed[ii, :, jj]
            top = np.where(vm & ~np.isnan(sp), sp, -np.inf).max(axis=1, initial=-np.inf)   # nanmax over valid
            v0[ii, jj] = np.maximum(1.0, top.astype(np.float64))
        self.reactive = ok
        self.replayed = int((valid[:, 0] & ~ok).sum())
        """Agents logged at frame 0 that replay their logs (pedestrians, objects, no path...)."""
        self.replayed_vehicles = (vehicle & valid[:, 0] & ~ok).sum(axis=1)
        """(B,) vehicles that replay their logs because they have no path to follow."""
        self.paths, self.stations, self.v0 = paths, stations, v0
        self._path_x, self._path_y = paths[..., 0].ravel(), paths[..., 1].ravel()   # flat (B * A * T,) for _pose
        self.s = np.zeros((b, a))
        self.v = np.where(ok, np.nan_to_num(speed[:, 0]), 0.0)
        self.end = np.where(ok, np.max(np.where(np.isfinite(stations), stations, 0.0), axis=2), 0.0)
        self.n_points = np.isfinite(stations).sum(axis=2)
        self.seg = np.zeros((b, a), np.int64)
        """Current path segment of each agent (stations only grow, so it only advances)."""

    def step(self, t: int, ego_box: np.ndarray, ego_v: np.ndarray, active: np.ndarray) -> None:
        """Advance the reactive agents to frame t (rows ``active``) and write boxes/speeds/validity of frame t.

        ``ego_box`` (B, 5) the ego's centre x, y, yaw, length, width at frame t - 1; ``ego_v`` (B,) [m/s].
        """
        if not self.reactive.any() or t >= self.valid.shape[1]:
            return
        rows = np.flatnonzero(active & self.reactive.any(axis=1))
        if not len(rows):
            return
        g, lead_v = self._leaders(rows, t, ego_box, ego_v)
        v = self.v[rows]
        acc = idm_accel(v, self.v0[rows], g, v - lead_v, self.p)
        v_new = np.maximum(v + acc * self.dt, 0.0)
        s_new = np.minimum(self.s[rows] + v_new * self.dt, self.end[rows])
        r = self.reactive[rows]
        self.v[rows] = np.where(r, np.where(s_new >= self.end[rows], 0.0, v_new), self.v[rows])
        self.s[rows] = np.where(r, s_new, self.s[rows])
        x, y, yaw = self._pose(rows)
        box = self.boxes[rows, t]
        box[..., 0] = np.where(r, x, box[..., 0])
        box[..., 1] = np.where(r, y, box[..., 1])
        box[..., 2] = np.where(r, yaw, box[..., 2])
        box[..., 3:] = np.where(r[..., None], self.boxes[rows, 0][..., 3:], box[..., 3:])
        self.boxes[rows, t] = box
        self.speed[rows, t] = np.where(r, self.v[rows], self.speed[rows, t])
        self.valid[rows, t] = self.valid[rows, t] | r

    def _leaders(self, rows: np.ndarray, t: int, ego_box: np.ndarray, ego_v: np.ndarray):
        """IDM leader of every reactive agent of ``rows`` at frame t - 1: gaps (k, A) float32 [m] (inf: free
        road) and the leaders' speeds (k, A) float32 [m/s]; entries of non-reactive agents are unused.

        The leader is the candidate (an agent valid at t - 1, or the ego) with the smallest gap among those
        ahead (``0 < lon < LOOKAHEAD_M``, ``|lat| < LATERAL_M + width / 2`` in the agent's frame), the lowest
        candidate index on a tie: the argmin over all (agent, candidate) pairs of a dense (k, A, A + 1) test.
        Every candidate ahead lies inside the axis-aligned bounding box of that strip, so a sweep along x
        (candidates sorted by episode, then x; one x-window per agent from its strip's extent, widened by
        a margin far beyond float32 rounding) lists a superset of them, a y-window from the same box
        thins them; the exact float32 test, the same arithmetic as the dense one, then runs on the pairs left.
        """
        k, n_agents = len(rows), self.valid.shape[2]
        prev = self.boxes[rows, t - 1]                                    # (k, A, 5) float32
        c, s = np.cos(prev[..., 2]), np.sin(prev[..., 2])                 # (k, A), as the dense test
        g = np.full((k, n_agents), np.inf, np.float32)
        lead = np.zeros((k, n_agents), np.int64)
        # candidates (agents valid at t - 1, then the ego as column A) and the agents that need a leader,
        # as flat lists; the candidates sorted by (episode row, x)
        ego = ego_box[rows].astype(np.float32)
        ce, cc = np.nonzero(self.valid[rows, t - 1])
        ce, cc = np.concatenate([ce, np.arange(k)]), np.concatenate([cc, np.full(k, n_agents)])
        cbox = np.concatenate([prev[ce[:-k], cc[:-k]], ego], axis=0)      # (Nc, 5) float32
        cx64 = cbox[:, 0].astype(np.float64)
        lo_x, hi_x = float(cx64.min()), float(cx64.max())
        half_w = LATERAL_M + 0.5 * float(cbox[:, 4].max()) + _SWEEP_MARGIN_M
        reach = LOOKAHEAD_M + half_w
        span = hi_x - lo_x + 2.0 * reach + 1.0                           # one x band per episode row
        key = ce * span + (cx64 - lo_x)
        order = np.argsort(key, kind="stable")
        key, ce, cc, cbox = key[order], ce[order], cc[order], cbox[order]
        re, ra = np.nonzero(self.reactive[rows])
        rbox = prev[re, ra]                                               # (Nr, 5) float32
        rc, rs = c[re, ra], s[re, ra]
        # x extent of each agent's strip (lon in [0, LOOKAHEAD_M], |lat| <= half_w), as key bounds
        c64 = rc.astype(np.float64)
        ext = np.abs(rs.astype(np.float64)) * half_w + _SWEEP_MARGIN_M
        base = re * span + (rbox[:, 0].astype(np.float64) - lo_x)
        first = np.searchsorted(key, base + np.minimum(0.0, LOOKAHEAD_M * c64) - ext, side="left")
        stop = np.searchsorted(key, base + np.maximum(0.0, LOOKAHEAD_M * c64) + ext, side="right")
        count = stop - first
        total = int(count.sum())
        if not total:
            return g, np.take_along_axis(self._cand_v(rows, t, ego_v), lead, axis=1)
        pr = np.repeat(np.arange(len(re)), count)                         # pair -> agent (grouped)
        pj = first[pr] + (np.arange(total) - (np.cumsum(count) - count)[pr])   # pair -> sorted candidate
        # y extent of the strip, the same way; then not its own leader
        cy, ry = cbox[pj, 1].astype(np.float64), rbox[pr, 1].astype(np.float64)
        s64 = rs.astype(np.float64)[pr]
        ext_y = np.abs(c64[pr]) * half_w + _SWEEP_MARGIN_M
        j = cc[pj]
        keep = ((cy >= ry + np.minimum(0.0, LOOKAHEAD_M * s64) - ext_y) & (cy <= ry + np.maximum(0.0, LOOKAHEAD_M * s64)
                + ext_y) & (j != ra[pr]))
        keep = np.flatnonzero(keep)
        pr, pj, j = pr[keep], pj[keep], j[keep]
        # the dense test's float32 arithmetic, pair by pair
        cb, rb = cbox[pj], rbox[pr]
        dx = cb[:, 0] - rb[:, 0]
        dy = cb[:, 1] - rb[:, 1]
        ca, sa = rc[pr], rs[pr]
        lon = ca * dx + sa * dy
        lat = -sa * dx + ca * dy
        half = 0.5 * (rb[:, 3] + cb[:, 3])
        ahead = (lon > 0.0) & (lon < LOOKAHEAD_M) & (np.abs(lat) < LATERAL_M + 0.5 * cb[:, 4])
        if ahead.any():
            ahead = np.flatnonzero(ahead)
            pr, j, gap = pr[ahead], j[ahead], (lon - half)[ahead]
            # the smallest gap per agent, then the lowest candidate index among equal gaps (argmin's tie rule)
            first_pair = np.flatnonzero(np.concatenate([[True], pr[1:] != pr[:-1]]))
            gmin = np.minimum.reduceat(gap, first_pair)
            seg = np.repeat(np.arange(len(first_pair)), np.diff(np.append(first_pair, len(pr))))
            jmin = np.minimum.reduceat(np.where(gap == gmin[seg], j, n_agents + 1), first_pair)
            agent = pr[first_pair]
            g[re[agent], ra[agent]] = gmin
            lead[re[agent], ra[agent]] = jmin
        return g, np.take_along_axis(self._cand_v(rows, t, ego_v), lead, axis=1)

    def _cand_v(self, rows: np.ndarray, t: int, ego_v: np.ndarray) -> np.ndarray:
        """(k, A + 1) float32 speeds [m/s] at frame t - 1 of the agents, then the ego."""
        return np.concatenate([self.speed[rows, t - 1], ego_v[rows, None].astype(np.float32)], axis=1)

    def _pose(self, rows: np.ndarray):
        """(x, y, yaw) of the reactive agents of ``rows`` at their stations along their paths (k, A).

        Reads the (B, A, T) path arrays at each agent's current segment only, through flat indices (no
        per-step copy of the paths)."""
        s = self.s[rows]
        last = np.maximum(self.n_points[rows] - 2, 0)
        j = self.seg[rows]
        n_t = self.stations.shape[2]
        base = (rows[:, None] * self.s.shape[1] + np.arange(self.s.shape[1])[None, :]) * n_t   # (k, A)
        st = self.stations.reshape(-1)
        while True:  # a step moves an agent past at most a few logged poses
            nxt = st[base + np.minimum(j + 1, n_t - 1)]
            move = (j < last) & (nxt <= s)
            if not move.any():
                break
            j = j + move
        self.seg[rows] = j
        i0 = base + j
        x0, x1, y0, y1 = self._path_x[i0], self._path_x[i0 + 1], self._path_y[i0], self._path_y[i0 + 1]   # (k, A)
        s0, s1 = st[i0], st[i0 + 1]
        seg = np.subtract(s1, s0, out=np.zeros_like(s1), where=np.isfinite(s1) & np.isfinite(s0))
        u = np.clip(np.where(seg > 1e-9, (s - s0) / np.maximum(seg, 1e-9), 0.0), 0.0, 1.0)
        dx, dy = x1 - x0, y1 - y0
        return x0 + u * dx, y0 + u * dy, np.arctan2(dy, dx)
