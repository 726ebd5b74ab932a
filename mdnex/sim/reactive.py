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
is vectorised over the batch (B, A) and the candidates (B, A, A + 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from mdnex.errors import require_positive
from mdnex.geometry.route import path_stations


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
        for i, j in zip(*np.nonzero(ok)):   # once per agent: its logged path
            k = valid[i, :, j]
            xy = boxes[i, k, j, :2].astype(np.float64)
            st = path_stations(xy[:, 0], xy[:, 1])
            if len(xy) < 2 or st[-1] < 1.0:
                ok[i, j] = False
                continue
            paths[i, j, : len(xy)], stations[i, j, : len(xy)] = xy, st
            paths[i, j, len(xy):] = xy[-1]
            v0[i, j] = max(1.0, float(np.nanmax(speed[i, k, j])))
        self.reactive = ok
        self.replayed = int((valid[:, 0] & ~ok).sum())
        """Agents logged at frame 0 that replay their logs (pedestrians, objects, no path...)."""
        self.replayed_vehicles = (vehicle & valid[:, 0] & ~ok).sum(axis=1)
        """(B,) vehicles that replay their logs because they have no path to follow."""
        self.paths, self.stations, self.v0 = paths, stations, v0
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
        rows = np.nonzero(active & self.reactive.any(axis=1))[0]
        if not len(rows):
            return
        prev = self.boxes[rows, t - 1]                                    # (k, A, 5) float32
        cand = np.concatenate([prev, ego_box[rows, None].astype(np.float32)], axis=1)   # (k, A+1, 5)
        cand_ok = np.concatenate([self.valid[rows, t - 1], np.ones((len(rows), 1), bool)], axis=1)
        cand_v = np.concatenate([self.speed[rows, t - 1], ego_v[rows, None].astype(np.float32)], axis=1)
        c, s = np.cos(prev[..., 2]), np.sin(prev[..., 2])                 # (k, A)
        dx = cand[:, None, :, 0] - prev[:, :, None, 0]                    # (k, A, A+1)
        dy = cand[:, None, :, 1] - prev[:, :, None, 1]
        lon = c[..., None] * dx + s[..., None] * dy
        lat = -s[..., None] * dx + c[..., None] * dy
        half = 0.5 * (prev[:, :, None, 3] + cand[:, None, :, 3])
        ahead = ((lon > 0.0) & (lon < LOOKAHEAD_M) & (np.abs(lat) < LATERAL_M + 0.5 * cand[:, None, :, 4])
                 & cand_ok[:, None])
        a_idx = np.arange(prev.shape[1])
        ahead[:, a_idx, a_idx] = False                                    # not its own leader
        gap = np.where(ahead, lon - half, np.inf)
        lead = np.argmin(gap, axis=2)                                     # (k, A)
        g = np.take_along_axis(gap, lead[..., None], axis=2)[..., 0]
        lead_v = np.take_along_axis(cand_v[:, None, :], lead[..., None], axis=2)[..., 0]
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
        box[..., 3:] = np.where(r[..., None], self.boxes[rows, 0, :, 3:], box[..., 3:])
        self.boxes[rows, t] = box
        self.speed[rows, t] = np.where(r, self.v[rows], self.speed[rows, t])
        self.valid[rows, t] = self.valid[rows, t] | r

    def _pose(self, rows: np.ndarray):
        """(x, y, yaw) of the reactive agents of ``rows`` at their stations along their paths."""
        st, xy, s = self.stations[rows], self.paths[rows], self.s[rows]
        last = np.maximum(self.n_points[rows] - 2, 0)
        j = self.seg[rows]
        while True:  # a step moves an agent past at most a few logged poses
            nxt = np.take_along_axis(st, np.minimum(j + 1, st.shape[2] - 1)[..., None], axis=2)[..., 0]
            move = (j < last) & (nxt <= s)
            if not move.any():
                break
            j = j + move
        self.seg[rows] = j
        p0 = np.take_along_axis(xy, j[..., None, None].repeat(2, -1), axis=2)[..., 0, :]
        p1 = np.take_along_axis(xy, (j + 1)[..., None, None].repeat(2, -1), axis=2)[..., 0, :]
        s0 = np.take_along_axis(st, j[..., None], axis=2)[..., 0]
        s1 = np.take_along_axis(st, (j + 1)[..., None], axis=2)[..., 0]
        seg = np.subtract(s1, s0, out=np.zeros_like(s1), where=np.isfinite(s1) & np.isfinite(s0))
        u = np.clip(np.where(seg > 1e-9, (s - s0) / np.maximum(seg, 1e-9), 0.0), 0.0, 1.0)
        pos = p0 + u[..., None] * (p1 - p0)
        d = p1 - p0
        yaw = np.arctan2(d[..., 1], d[..., 0])
        return pos[..., 0], pos[..., 1], yaw
