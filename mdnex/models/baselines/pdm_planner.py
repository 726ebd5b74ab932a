"""A rule-based planner on the perception-given track, in the spirit of PDM-Closed.

What it takes from PDM-Closed (Dauner et al., 2023, "Parting with Misconceptions about
Learning-based Vehicle Motion Planning"):

* proposals that follow the route centreline, made by the Intelligent Driver Model with
  several target speeds and by a few lateral offsets of the centreline;
* every proposal forecast over a short horizon (4 s at 10 Hz) with the rollout's own
  kinematic bicycle (:func:`mdnex.sim.bicycle.step`) tracking it by pure pursuit, while the
  other road users are forecast at constant velocity;
* a rule-based score that selects the proposal: multiplicative penalties (at-fault
  collision, leaving the drivable corridor, running an active stop point) times a weighted
  mean of progress, time-to-collision and comfort. Only the first control of the chosen
  proposal is sent; the planner replans at every 10 Hz query.

What it simplifies:

* no learned offset (PDM-Hybrid's correction network): it is purely rule-based;
* no lane-graph search: the centreline is the navigation route given at reset
  (``EpisodeInfo.route``), densified by :class:`~mdnex.models.baselines.tracking.DenseRoute`;
* constant-velocity forecasts without a map: a road user near the route that heads along it or
  against it keeps its speed along the route at its lateral offset (so oncoming and leading
  traffic follows the road's bends instead of drifting across it), any other one moves in a
  straight line with its box heading held;
* simplified scoring: no speed-limit term (lane limits are not observed), no
  driving-direction term, comfort from bounds on acceleration, lateral acceleration and
  yaw rate only (no jerk), at fault reduced to "the ego moves and the other box is not
  behind it", and a small lane-centring term that makes the centreline win ties;
* the IDM target speed is a time-keeping pace along the route (no speed limits are
  observed), never below the current speed, capped by the route's curvature ahead.

Speed control of a proposal: :func:`mdnex.sim.reactive.idm_accel` (the reactive agents'
IDM) with respect to the nearest of (a) the forecast agent boxes that overlap the ego's
corridor ahead on the route at that time or within the next second (lead vehicles, and
pedestrians, cyclists or vehicles crossing into the corridor) and (b) the signalised stop
points on the route ahead: red ones that braking within the rollout's limit can still stop
for, yellow ones only where comfortable braking can. A speed scale of 0 brakes to rest
instead. The speed is ramped to rest at the goal (``v <= sqrt(2 b d_goal)``, never moving
on once there), so the ego ends in the goal band whatever the goal's kind: a stop goal
(route shorter than the rules' ``goal_stationary_below_m``) is reached at rest and held
there, the others end on entering the band.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mdnex import constants as C
from mdnex.geometry.boxes import obb_overlap
from mdnex.geometry.se2 import wrap_angle
from mdnex.models.baselines.tracking import (
    DenseRoute,
    curvature_speed_limit,
    lookahead_array,
    lookahead_m,
    pure_pursuit_steer,
    pure_pursuit_steer_array,
    timed_speed_mps,
)
from mdnex.plugin import EpisodeInfo, ModelPlugin
from mdnex.sim import bicycle
from mdnex.sim.bicycle import RolloutModel
from mdnex.sim.observation import AGENT_OBS_FIELDS, EGO_FIELDS, SIGNAL_OBS_FIELDS, Actions, Observations
from mdnex.sim.reactive import IDMParams, idm_accel

_SPEED = EGO_FIELDS.index("speed_mps")
_AGENT_COLUMNS = ("x_m", "y_m", "yaw_rad", "length_m", "width_m", "vx_mps", "vy_mps", "class_id")
_SIGNAL_COLUMNS = ("distance_m", "stop_x_m", "stop_y_m", "state_code")
_A = [AGENT_OBS_FIELDS.index(c) for c in _AGENT_COLUMNS]     # the columns in the order used below
_S = [SIGNAL_OBS_FIELDS.index(c) for c in _SIGNAL_COLUMNS]
_RED = C.SIGNAL_STATES.index("red")
_YELLOW = C.SIGNAL_STATES.index("yellow")

# --- planner constants ---------------------------------------------------------------------------
GRID_M = 0.5
"""Spacing of the resampled route [m] (station lookups are then index arithmetic)."""
FORECAST_STEP_S = 0.5
"""Agent boxes are placed on the route every this many seconds of the horizon (linear in between)."""
ANTICIPATE_S = 1.0
"""The IDM follows an agent from this long before its forecast box enters the ego's corridor [s]."""
ALONG_LATERAL_M = 6.0
ALONG_HEADING_RAD = 0.4363323129985824
"""Road users within ALONG_LATERAL_M of the route whose box heads along it or against it within this
angle (25 degrees) are forecast along the route (constant speed, constant lateral offset)."""
CORRIDOR_MARGIN_M = 0.4
"""An agent box blocks the ego's corridor when it comes within this of the ego's side [m]."""
STOP_MARGIN_M = 0.5
"""The IDM treats a stop point as an obstacle this far before it [m] (it then keeps its minimum gap)."""
GOAL_DECEL_MPS2 = 2.5
"""Braking of the ramp to rest at the goal [m/s^2] (as the ``pure-pursuit`` tracker's)."""
CORRIDOR_M = 1.5
"""Drivable corridor: a proposal whose rear axle strays farther than this from the route scores 0 [m]."""
TTC_S = (0.5, 1.0)
"""Time-to-collision probes [s]: the ego box pushed ahead at its speed for this long."""
TTC_EVERY = 5
"""Time to collision is probed at every this-many forecast steps."""
PROGRESS_MIN_M = 2.0
"""Below this best progress [m] every proposal gets a full progress score."""
WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0, "centring": 1.0}
"""Weights of the scored terms; the multiplicative penalties multiply their weighted mean."""
COMFORT = {"accel_max_mps2": 2.40, "accel_min_mps2": -4.05, "lat_accel_mps2": 4.89, "yaw_rate_radps": 0.95}
"""Comfort bounds over the horizon (nuPlan's comfort thresholds, without the jerk ones)."""
OBJECT_COLLISION_FACTOR = 0.5
"""Multiplier of a proposal that hits a static object (rules ``object_classes``); other road users: 0."""
IDM = IDMParams(accel_max_mps2=1.5, decel_comfort_mps2=3.0, decel_max_mps2=8.0, min_gap_m=2.0,
                headway_s=1.5, delta=4.0)
"""The ego's IDM: the reactive agents' parameters with a livelier 1.5 m/s^2 acceleration."""


def box_overlaps(ego: np.ndarray, other: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """:func:`~mdnex.geometry.boxes.obb_overlap` of every ego box (5, K, B, Q) with every other box
    (5, K, B, A) of its time step and episode where ``mask`` (K, B, Q, A); boxes are centre x, y, yaw,
    length, width. Only the boxes that come near the disc holding all Q ego boxes of their step go
    through the exact test."""
    cx, cy = ego[0].mean(axis=-1), ego[1].mean(axis=-1)                           # (K, B)
    er = 0.5 * np.hypot(ego[3], ego[4])
    spread = (np.hypot(ego[0] - cx[..., None], ego[1] - cy[..., None]) + er).max(axis=-1)
    reach = spread[..., None] + 0.5 * np.hypot(other[3], other[4])                # (K, B, A)
    near = (other[0] - cx[..., None]) ** 2 + (other[1] - cy[..., None]) ** 2 <= reach * reach
    out = np.zeros(mask.shape, bool)
    k, b, a = np.nonzero(near)
    if len(k):
        e = ego[:, k, b, :]                                                       # (5, n, Q)
        o = other[:, k, b, a][..., None]                                          # (5, n, 1)
        out[k, b, :, a] = obb_overlap(*e, *o) & mask[k, b, :, a]
    return out


@dataclass
class _Track:
    route: DenseRoute
    grid: np.ndarray           # (M, 4) the route every GRID_M: x, y, cos(yaw), sin(yaw)
    wheelbase_m: float
    rac_m: float               # rear axle to box centre [m]
    length_m: float
    width_m: float
    rollout: RolloutModel
    duration_s: float
    goal_time_s: float         # time limit - goal_lead_s: when the goal is due
    pace_mps: float            # route length / goal time
    class_factor: np.ndarray   # (len(AGENT_CLASSES),) collision multiplier per agent class
    stopped_mps: float         # rules: a contact below this ego speed is not the ego's fault
    rear_bearing_rad: float    # rules: a box at a larger bearing is behind the ego
    station_m: float | None = None


class PDMPlannerModel(ModelPlugin):
    """See the module docstring. Configuration: ``lateral_offsets_m`` (centreline offsets of the
    proposals, left positive), ``speed_scales`` (IDM target-speed factors; 0 = brake to rest),
    ``horizon_s`` (forecast length) and ``lat_accel_mps2`` (the curvature speed cap)."""

    name = "pdm-planner"
    description = "PDM-Closed-style planner: IDM proposals along the route scored against forecast agents and signals."
    inputs = frozenset({"pose", "goal", "ego", "agents", "signals"})

    def __init__(self, lateral_offsets_m: Sequence[float] = (0.0, -0.5, 0.5),
                 speed_scales: Sequence[float] = (1.0, 0.6, 0.0), horizon_s: float = 4.0,
                 lat_accel_mps2: float = 2.5) -> None:
        offsets = [float(o) for o in lateral_offsets_m]
        scales = [float(f) for f in speed_scales]
        if not offsets or any(not abs(o) <= 1.0 for o in offsets):
            raise ValueError(f"lateral_offsets_m must be non-empty, each within +-1 m, got {offsets}")
        if not scales or any(not 0.0 <= f <= 2.0 for f in scales):
            raise ValueError(f"speed_scales must be non-empty, each within [0, 2], got {scales}")
        if not 0.5 <= float(horizon_s) <= 10.0:
            raise ValueError(f"horizon_s must be within [0.5, 10] s, got {horizon_s}")
        if not float(lat_accel_mps2) > 0:
            raise ValueError(f"lat_accel_mps2 must be positive, got {lat_accel_mps2}")
        super().__init__(lateral_offsets_m=offsets, speed_scales=scales, horizon_s=float(horizon_s),
                         lat_accel_mps2=float(lat_accel_mps2))
        self.horizon_s = float(horizon_s)
        self.lat_accel_mps2 = float(lat_accel_mps2)
        # proposals (Q,): every offset with every speed scale; the first offset and scale first
        self._offsets = np.asarray(offsets)
        self._q_oi = np.repeat(np.arange(len(offsets)), len(scales))
        self._q_off = self._offsets[self._q_oi]
        self._q_scale = np.tile(np.asarray(scales), len(offsets))
        self._tracks: dict[str, _Track] = {}
        self._grid = np.zeros((0, 4))    # the queried episodes' route samples: x, y, cos(yaw), sin(yaw)
        self._delta = np.zeros((0, 4))   # difference to the next sample
        self._stacked: tuple[str, ...] | None = None   # whose routes the grid holds, in this order
        self._first: dict[str, int] = {}                # an episode's first row in the grid

    # --- reset ---------------------------------------------------------------------------------------
    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for info in episodes:
            route = DenseRoute.from_route(info.route)
            rules = info.rules
            ro = rules.rollout
            goal_time = max(float(info.time_limit_s) - rules.episode.goal_lead_s, ro.dt_s)
            fault = rules.infractions.at_fault_collision
            objects = set(fault.object_classes)
            v = info.vehicle
            self._tracks[info.episode_id] = _Track(
                route=route, grid=_route_grid(route), wheelbase_m=float(v.wheelbase_m),
                rac_m=float(v.rear_axle_to_center_m), length_m=float(v.length_m), width_m=float(v.width_m),
                rollout=ro, duration_s=float(info.time_limit_s), goal_time_s=goal_time,
                pace_mps=route.length_m / goal_time,
                class_factor=np.array([OBJECT_COLLISION_FACTOR if c in objects else 0.0 for c in C.AGENT_CLASSES]),
                stopped_mps=float(fault.stopped_speed_mps),
                rear_bearing_rad=float(np.deg2rad(fault.rear_bearing_deg)))

    def _stack(self, episode_ids: tuple[str, ...]) -> None:
        """Stack the route grids of the queried episodes (again only when that set changes)."""
        if episode_ids == self._stacked:
            return
        grids = [self._tracks[e].grid for e in dict.fromkeys(episode_ids)]
        n = np.array([len(g) for g in grids], np.int64)
        self._first = dict(zip(dict.fromkeys(episode_ids), (np.cumsum(n) - n).tolist()))
        self._grid = np.concatenate(grids)
        self._delta = np.diff(self._grid, axis=0, append=self._grid[-1:])
        self._stacked = episode_ids

    # --- route lookups (batched, any shape) ----------------------------------------------------------
    def _at(self, base: np.ndarray, last: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(..., 4) route x, y, cos(yaw), sin(yaw) at stations ``s``, linear between samples and straight
        on beyond both ends; ``base`` is the route's first row in the grid, ``last`` its sample count - 2."""
        u = s * (1.0 / GRID_M)
        i0 = np.maximum(np.minimum(np.floor(u), last), 0.0)
        j = (base + i0).astype(np.int64)
        return self._grid[j] + (u - i0)[..., None] * self._delta[j]

    def _project(self, base, last, s, px, py):
        """One tangent step from stations ``s`` towards the projection of (px, py): (station, lateral, route)."""
        r = self._at(base, last, s)
        dx, dy = px - r[..., 0], py - r[..., 1]
        return s + dx * r[..., 2] + dy * r[..., 3], dy * r[..., 2] - dx * r[..., 3], r

    # --- act -----------------------------------------------------------------------------------------
    def act(self, observations: Observations) -> Actions:
        self._stack(tuple(observations.episode_ids))
        n = len(observations)
        steer, speed = np.zeros(n), np.zeros(n)
        texts: list[str | None] = [None] * n
        tracks = [self._tracks[e] for e in observations.episode_ids]
        groups: dict[RolloutModel, list[int]] = {}
        for i, tr in enumerate(tracks):
            groups.setdefault(tr.rollout, []).append(i)
        for model, rows in groups.items():   # one group unless episodes run under different rules
            idx = np.asarray(rows, np.int64)
            st, sp, why = self._plan(observations, idx, [tracks[i] for i in idx], model)
            steer[idx], speed[idx] = st, sp
            for k, i in enumerate(rows):
                texts[i] = why[k]
        return Actions(steer_rad=steer, speed_norm=speed, explanation=tuple(texts))

    def _plan(self, obs: Observations, idx: np.ndarray, tracks: list[_Track], model: RolloutModel):
        b, q = len(idx), len(self._q_off)
        dt = model.dt_s
        n_steps = max(1, int(round(self.horizon_s / dt)))
        pose = np.asarray(obs.pose, np.float64)[idx]
        ego = getattr(obs, "ego", None)
        v0 = np.maximum(np.nan_to_num(np.asarray(ego, np.float64)[idx, _SPEED]), 0.0) if ego is not None \
            else np.zeros(b)
        t_s = np.asarray(obs.frame_index, np.float64)[idx] * dt
        base = np.array([self._first[e] for e in np.asarray(obs.episode_ids, dtype=object)[idx]], np.float64)
        last = np.array([len(tr.grid) - 2 for tr in tracks], np.float64)
        wb = np.array([tr.wheelbase_m for tr in tracks])
        rac = np.array([tr.rac_m for tr in tracks])
        length = np.array([tr.length_m for tr in tracks])
        width = np.array([tr.width_m for tr in tracks])
        front = rac + 0.5 * length
        s_goal = np.array([tr.route.length_m for tr in tracks])

        # the ego on its route (the tracker's windowed projection) and its IDM target speed
        s_ego, v_des = np.empty(b), np.empty(b)
        for k, tr in enumerate(tracks):
            tr.station_m = tr.route.project(float(pose[k, 0]), float(pose[k, 1]), tr.station_m)
            s_ego[k] = tr.station_m
            cruise = timed_speed_mps(tr.route, tr.station_m, t_s[k], tr.duration_s, model.v_max_mps,
                                     arrive_before_s=tr.duration_s - tr.goal_time_s + 1.0)
            cruise = max(min(cruise, 1.5 * tr.pace_mps + 2.0), float(v0[k]))   # early is fine: keep speed
            v_des[k] = curvature_speed_limit(tr.route, tr.station_m, cruise, self.lat_accel_mps2,
                                             stop_at_goal=False)
        s_ego, lat0, _ = self._project(base, last, s_ego, pose[:, 0], pose[:, 1])

        agents = _agent_rows(getattr(obs, "agents", None), idx, b)
        fa = self._forecast(agents, base, last, s_ego, width, n_steps, dt)
        stops = self._stops(getattr(obs, "signals", None), idx, b, base, last, s_ego, front, v0, model)
        cand = _candidates(fa, stops, self._q_oi, n_steps)

        # --- proposals: IDM along offset centrelines, tracked by pure pursuit on the bicycle -----------
        def per_q(a):
            return np.repeat(np.asarray(a, np.float64)[:, None], q, axis=1)

        x, y, yaw, v, s = (per_q(a) for a in (pose[:, 0], pose[:, 1], pose[:, 2], v0, s_ego))
        bq, lq, wbq = per_q(base), per_q(last), per_q(wb)
        off = self._q_off[None, :]
        target_v = self._q_scale[None, :] * v_des[:, None]
        braking = np.broadcast_to(self._q_scale[None, :] <= 0.0, (b, q))
        front_q, rac_q, goal_q = front[:, None], rac[:, None], s_goal[:, None]
        traj = np.empty((6, n_steps + 1, b, q))     # x, y, yaw, v, station, lateral
        traj[:, 0] = x, y, yaw, v, s, per_q(lat0)
        steers = np.empty((n_steps, b, q))
        bi, qi = np.arange(b)[:, None], np.arange(q)[None, :]
        inf, zero = np.full((b, q), np.inf), np.zeros((b, q))
        two, bq2, lq2 = np.empty((b, q, 2)), bq[..., None], lq[..., None]
        gap0 = lead0 = None
        r = self._at(bq, lq, s + lookahead_array(v))          # the pure-pursuit target of step 0
        for k in range(n_steps):
            # pure pursuit to the offset centreline, one speed-scheduled look-ahead ahead
            st = pure_pursuit_steer_array(x, y, yaw, r[..., 0] - off * r[..., 3], r[..., 1] + off * r[..., 2], wbq)
            # IDM with respect to the nearest obstacle in the corridor ahead (agent or stop point)
            if cand is None:
                gap, dv = inf, zero
            else:
                ahead = cand["block"][:, :, k] & (cand["centre"][:, None, k] > (s + rac_q)[..., None])
                gaps = np.where(ahead, cand["near"][:, None, k] - (s + front_q)[..., None], np.inf)
                lead = np.argmin(gaps, axis=-1)
                gap = gaps[bi, qi, lead]
                dv = v - np.where(gap < np.inf, cand["speed"][bi, k, lead], v)
                if k == 0:
                    gap0, lead0 = gap, lead
            acc = idm_accel(v, target_v, gap, dv, IDM)
            v_cmd = np.minimum(np.where(braking, 0.0, np.maximum(v + acc * dt, 0.0)),
                               np.sqrt(np.maximum(goal_q - s, 0.0) * (2.0 * GOAL_DECEL_MPS2)))
            x, y, yaw, v = bicycle.step(x, y, yaw, v, st, v_cmd, wbq, model)
            # the new station (one tangent step from dead reckoning) and the next step's target, in one lookup
            s_pred = s + v * dt
            two[..., 0] = s_pred
            np.add(s_pred, lookahead_array(v), out=two[..., 1])
            both = self._at(bq2, lq2, two)
            rp, r = both[..., 0, :], both[..., 1, :]
            dx, dy = x - rp[..., 0], y - rp[..., 1]
            s = s_pred + dx * rp[..., 2] + dy * rp[..., 3]
            steers[k] = st
            traj[:, k + 1] = x, y, yaw, v, s, dy * rp[..., 2] - dx * rp[..., 3]

        score, collide = self._score(tracks, fa, stops, traj, steers, rac, length, width, wb, s_goal, model)
        best = np.argmax(score, axis=1)
        r_ = np.arange(b)
        # the control: the tracker's pure pursuit on the chosen proposal, and its first speed
        steer_out = np.empty(b)
        for k, tr in enumerate(tracks):
            o = float(self._q_off[best[k]])
            p = self._at(base[k], last[k], np.asarray(s_ego[k] + lookahead_m(float(v0[k]))))
            steer_out[k] = pure_pursuit_steer(float(pose[k, 0]), float(pose[k, 1]), float(pose[k, 2]),
                                              float(p[0] - o * p[3]), float(p[1] + o * p[2]), tr.wheelbase_m)
        v_first = traj[3, 1, r_, best]
        speed_norm = np.clip(v_first / model.v_max_mps, 0.0, 1.0)
        # a one-line rationale of the choice
        n_agents = fa["n"]
        why = []
        for k in range(b):
            j = best[k]
            g = float(gap0[k, j]) if gap0 is not None else np.inf
            cause = None      # the IDM's obstacle, when near enough to shape the speed
            close = 2.0 * (IDM.min_gap_m + v0[k] * IDM.headway_s) + v0[k] ** 2 / IDM.decel_comfort_mps2
            if np.isfinite(g) and g < close:
                cause = "stop" if lead0[k, j] >= n_agents else "agent"
            near_goal = s_goal[k] - s_ego[k] < v0[k] ** 2 / (2.0 * GOAL_DECEL_MPS2) + 3.0
            why.append(_explain(bool(collide[k, j]), cause, near_goal, float(v0[k]), float(v_first[k]),
                                float(self._q_off[j])))
        return steer_out, speed_norm, why

    # --- inputs --------------------------------------------------------------------------------------
    def _locate(self, base, last, s_ego, px, py):
        """Points (B, ...) on the route near the ego: (station, lateral, route x/y/cos/sin, inside the
        searched window from 10 m behind to 80 m ahead). The nearest sample of a 2 m grid of that
        window, then two tangent steps."""
        win = s_ego[:, None] + np.arange(-10.0, 80.0 + 1e-9, 2.0)[None, :]             # (B, W)
        w = self._at(base[:, None], last[:, None], win)
        extra = (None,) * (px.ndim - 1)
        wx, wy = w[(slice(None),) + extra + (slice(None), 0)], w[(slice(None),) + extra + (slice(None), 1)]
        nearest = np.argmin((px[..., None] - wx) ** 2 + (py[..., None] - wy) ** 2, axis=-1)
        s0 = np.take_along_axis(win[(slice(None),) + extra], nearest[..., None], axis=-1)[..., 0]
        bb, lb = base[(slice(None),) + extra], last[(slice(None),) + extra]
        s1, _, _ = self._project(bb, lb, s0, px, py)
        st, lat, r = self._project(bb, lb, s1, px, py)
        inside = (st > s_ego[(slice(None),) + extra] - 9.0) & (st < s_ego[(slice(None),) + extra] + 79.0)
        return st, lat, r, inside

    def _forecast(self, a: np.ndarray, base, last, s_ego, width, n_steps: int, dt: float) -> dict:
        """Constant-velocity agent boxes over the horizon and their place along the route.

        A road user near the route (within ALONG_LATERAL_M) heading along it or against it (within
        ALONG_HEADING_RAD) keeps its speed along the route at its lateral offset, so that oncoming
        and leading traffic follows the road's bends; every other one moves in a straight line at
        its velocity, its box heading held.

        ``boxes`` (B, K+1, A, 5), ``valid`` (B, A), ``cls`` (B, A); every FORECAST_STEP_S (the
        ``coarse`` steps): ``station`` (B, J, A) of the box centres, ``half_len`` (B, J, A) their
        extent along the route, ``v_lon`` (B, J, A) their speed along it and ``block`` (B, O, J, A)
        whether they overlap the corridor of each lateral offset."""
        b, na = a.shape[:2]
        valid = np.isfinite(a[..., 0])
        z = np.nan_to_num(a)
        t = np.arange(n_steps + 1) * dt
        boxes = np.empty((b, n_steps + 1, na, 5))
        boxes[..., 0] = z[:, None, :, 0] + z[:, None, :, 5] * t[None, :, None]
        boxes[..., 1] = z[:, None, :, 1] + z[:, None, :, 6] * t[None, :, None]
        boxes[..., 2] = z[:, None, :, 2]
        boxes[..., 3] = np.where(valid, z[..., 3], 0.1)[:, None]
        boxes[..., 4] = np.where(valid, z[..., 4], 0.1)[:, None]
        cls = np.clip(z[..., 7].astype(np.int64), 0, len(C.AGENT_CLASSES) - 1)
        every = max(1, int(round(FORECAST_STEP_S / dt)))
        coarse = np.unique(np.append(np.arange(0, n_steps + 1, every), n_steps))
        out = {"boxes": boxes, "valid": valid, "cls": cls, "n": na, "coarse": coarse}
        if na == 0:
            return out
        # road users along the route: constant speed along it, constant lateral offset
        s0, l0, r0, inside0 = self._locate(base, last, s_ego, z[..., 0], z[..., 1])         # (B, A)
        rel0 = z[..., 2] - np.arctan2(r0[..., 3], r0[..., 2])
        along = (valid & inside0 & (np.abs(l0) < ALONG_LATERAL_M)
                 & (np.abs(np.cos(rel0)) > np.cos(ALONG_HEADING_RAD)))
        if along.any():
            v_s = z[..., 5] * r0[..., 2] + z[..., 6] * r0[..., 3]
            sa = s0[:, None, :] + v_s[:, None, :] * t[None, :, None]                         # (B, K+1, A)
            ra = self._at(base[:, None, None], last[:, None, None], sa)
            keep = along[:, None, :]
            boxes[..., 0] = np.where(keep, ra[..., 0] - l0[:, None, :] * ra[..., 3], boxes[..., 0])
            boxes[..., 1] = np.where(keep, ra[..., 1] + l0[:, None, :] * ra[..., 2], boxes[..., 1])
            boxes[..., 2] = np.where(keep, np.arctan2(ra[..., 3], ra[..., 2]) + rel0[:, None, :], boxes[..., 2])
        # every FORECAST_STEP_S: where the boxes are along the route, and whose corridor they block
        cb = boxes[:, coarse]
        st, lat, r, inside = self._locate(base, last, s_ego, cb[..., 0], cb[..., 1])         # (B, J, A)
        rel = cb[..., 2] - np.arctan2(r[..., 3], r[..., 2])
        ac, as_ = np.abs(np.cos(rel)), np.abs(np.sin(rel))
        ln, wd = z[:, None, :, 3], z[:, None, :, 4]
        reach = 0.5 * width[:, None, None, None] + (0.5 * (ln * as_ + wd * ac))[:, None] + CORRIDOR_MARGIN_M
        block = (np.abs(lat[:, None] - self._offsets[None, :, None, None]) < reach) & (inside & valid[:, None])[:, None]
        v_lon = z[:, None, :, 5] * r[..., 2] + z[:, None, :, 6] * r[..., 3]
        if along.any():
            v_lon = np.where(along[:, None, :], v_s[:, None, :], v_lon)
        out.update(station=st, half_len=0.5 * (ln * ac + wd * as_), v_lon=v_lon, block=block)
        return out

    def _stops(self, sig, idx, b, base, last, s_ego, front, v0, model: RolloutModel) -> np.ndarray:
        """Stations (B, S) of the stop points to stop for (NaN elsewhere): red ones that braking within
        the rollout's limit can still stop for, yellow ones only where comfortable braking can.

        A stop point's station is its projection onto the route (searched from the given distance
        along the route), else the ego's station plus that distance."""
        if sig is None:
            return np.zeros((b, 0))
        sig = np.asarray(sig, np.float64)[idx]
        if sig.ndim != 3 or sig.shape[1] == 0:
            return np.zeros((b, 0))
        sig = sig[..., _S]
        code = np.nan_to_num(sig[..., 3], nan=-1.0)
        station = s_ego[:, None] + sig[..., 0]
        has_xy = np.isfinite(sig[..., 1]) & np.isfinite(sig[..., 2]) & np.isfinite(station)
        if has_xy.any():
            px, py, sp = np.nan_to_num(sig[..., 1]), np.nan_to_num(sig[..., 2]), np.nan_to_num(station)
            for _ in range(3):
                sp, lat, _ = self._project(base[:, None], last[:, None], sp, px, py)
            station = np.where(has_xy & (np.abs(lat) < 3.0), sp, station)
        d = station - STOP_MARGIN_M - (s_ego + front)[:, None]
        need = v0[:, None] ** 2 / (2.0 * np.maximum(d, 0.1))
        red = (code == _RED) & (need <= model.max_decel_mps2)
        yellow = (code == _YELLOW) & (need <= IDM.decel_comfort_mps2)
        active = (red | yellow) & np.isfinite(station) & (d > -STOP_MARGIN_M)
        return np.where(active, station, np.nan)

    # --- scoring -------------------------------------------------------------------------------------
    def _score(self, tracks, fa, stops, traj, steers, rac, length, width, wb, s_goal, model: RolloutModel):
        """Scores (B, Q) of the forecast proposals, and which of them hit a road user at fault."""
        xs, ys, yaws, vs, ss, ls = traj
        k1, b, q = xs.shape
        n_steps = k1 - 1
        never = n_steps + 1
        first_bad = np.full((b, q), never, np.int64)
        mult = np.ones((b, q))
        collide = np.zeros((b, q), bool)
        ttc_ok = np.ones((b, q), bool)
        if fa["n"]:
            stopped = np.array([tr.stopped_mps for tr in tracks])[None, :, None]
            rear = np.array([tr.rear_bearing_rad for tr in tracks])
            other = fa["boxes"].transpose(3, 1, 0, 2)                                    # (5, K+1, B, A)
            other = np.ascontiguousarray(other)
            cy, sy = np.cos(yaws), np.sin(yaws)
            ex, ey = xs + rac[None, :, None] * cy, ys + rac[None, :, None] * sy          # (K+1, B, Q)
            size = np.broadcast_to(np.stack([length, width])[:, None, :, None], (2,) + xs.shape)
            ego = np.concatenate([np.stack([ex, ey, yaws]), size])                       # (5, K+1, B, Q)
            valid = np.broadcast_to(fa["valid"][None, :, None, :], (k1, b, q, fa["n"]))
            ov = box_overlaps(ego, other, valid)
            judged = valid & ~ov[:1]                         # boxes overlapping already now are not judged
            ov &= judged
            moving = (vs > stopped)[..., None]
            fault = ov & moving
            if fault.any():
                kk, bb, qq, aa = np.nonzero(fault)           # at fault unless the other box is behind
                bearing = np.arctan2(other[1, kk, bb, aa] - ys[kk, bb, qq],
                                     other[0, kk, bb, aa] - xs[kk, bb, qq]) - yaws[kk, bb, qq]
                behind = np.abs(wrap_angle(bearing)) > rear[bb]
                fault[kk[behind], bb[behind], qq[behind], aa[behind]] = False
            hit = fault.any(axis=0)                                                     # (B, Q, A)
            if hit.any():
                factor = np.take_along_axis(np.array([tr.class_factor for tr in tracks]), fa["cls"], axis=1)
                mult = np.where(hit, factor[:, None, :], 1.0).min(axis=-1)
                anyf = fault.any(axis=-1)
                first_bad = np.where(anyf.any(axis=0), np.argmax(anyf, axis=0), never)
                collide = hit.any(axis=-1)
            # time to collision: the ego box pushed ahead at its speed, against the boxes then
            probe = np.arange(0, n_steps + 1, TTC_EVERY)
            for tau in TTC_S:
                dk = int(round(tau / model.dt_s))
                pr = probe[probe + dk <= n_steps]
                if not len(pr):
                    continue
                push = ego[:, pr].copy()
                push[0] += cy[pr] * vs[pr] * tau
                push[1] += sy[pr] * vs[pr] * tau
                tov = box_overlaps(push, other[:, pr + dk], judged[pr] & ~ov[pr] & moving[pr])
                ttc_ok &= ~tov.any(axis=(0, -1))
        # the drivable corridor around the route (an offset the ego already has is not held against it)
        out = np.abs(ls) > np.maximum(CORRIDOR_M, np.abs(ls[0]) + 0.05)[None]
        strays = out.any(axis=0)
        mult = np.where(strays, 0.0, mult)
        first_bad = np.minimum(first_bad, np.where(strays, np.argmax(out, axis=0), never))
        # running an active stop point with the front bumper
        if stops.shape[1]:
            fr = ss + (rac + 0.5 * length)[None, :, None]
            cross = ((fr[..., None] > stops[None, :, None, :]) & np.isfinite(stops)[None, :, None, :]).any(axis=-1)
            ran = cross.any(axis=0)
            mult = np.where(ran, 0.0, mult)
            first_bad = np.minimum(first_bad, np.where(ran, np.argmax(cross, axis=0), never))
        # the weighted terms
        prog = np.minimum(ss[-1], s_goal[:, None]) - ss[0]
        ok = mult > 0
        best = np.where(ok.any(axis=1), np.where(ok, prog, -np.inf).max(axis=1), prog.max(axis=1))[:, None]
        progress = np.where(best < PROGRESS_MIN_M, 1.0, np.clip(prog / np.maximum(best, 1e-6), 0.0, 1.0))
        acc = np.diff(vs, axis=0) / model.dt_s
        kappa = np.abs(np.tan(np.clip(steers, -model.max_steer_rad, model.max_steer_rad))) / wb[None, :, None]
        vm = vs[1:]
        comfort = ((acc <= COMFORT["accel_max_mps2"] + 1e-9) & (acc >= COMFORT["accel_min_mps2"] - 1e-9)
                   & (vm * vm * kappa <= COMFORT["lat_accel_mps2"])
                   & (vm * kappa <= COMFORT["yaw_rate_radps"])).all(axis=0)
        centring = 1.0 - np.abs(self._q_off)[None, :] / CORRIDOR_M
        w = WEIGHTS
        weighted = (w["progress"] * progress + w["ttc"] * ttc_ok + w["comfort"] * comfort
                    + w["centring"] * centring) / sum(w.values())
        score = mult * weighted
        # nothing is safe: the proposal whose first violation comes last, the slowest among equals
        fallback = (first_bad / never) * 1e-3 - self._q_scale[None, :] * 1e-6
        return np.where(score.max(axis=1, keepdims=True) > 0, score, fallback), collide


def _route_grid(route: DenseRoute) -> np.ndarray:
    """(M, 4) x, y, cos(yaw), sin(yaw) of a route every GRID_M of station (M >= 2)."""
    s = np.arange(0.0, max(float(route.station[-1]), GRID_M) + 1e-9, GRID_M)
    yaw = np.interp(s, route.station, np.unwrap(route.yaw))
    return np.column_stack([np.interp(s, route.station, route.x), np.interp(s, route.station, route.y),
                            np.cos(yaw), np.sin(yaw)])


def _agent_rows(a, idx: np.ndarray, b: int) -> np.ndarray:
    """The agents of the batch rows (B, A, 8) in ``_AGENT_COLUMNS`` order, padding rows NaN; slots that
    are padding in every row are dropped."""
    if a is None:
        return np.full((b, 0, len(_A)), np.nan)
    a = np.asarray(a, np.float64)[idx]
    if a.ndim != 3 or a.shape[1] == 0:
        return np.full((b, 0, len(_A)), np.nan)
    a = a[..., _A]
    ok = np.all(np.isfinite(a[..., :5]), axis=-1) & (a[..., 3] > 0) & (a[..., 4] > 0)
    keep = ok.any(axis=0)
    a, ok = a[:, keep], ok[:, keep]
    a[..., 5:7] = np.nan_to_num(a[..., 5:7])        # a box without a velocity stands still
    a[~ok] = np.nan
    return a


def _candidates(fa: dict, stops: np.ndarray, q_oi: np.ndarray, n_steps: int) -> dict | None:
    """The IDM's obstacles at each forecast step k < K: agents (A) then stop points (S).

    ``centre`` (B, K, C) station that must be ahead of the ego's box centre, ``near`` (B, K, C)
    station of the obstacle's near end, ``speed`` (B, K, C) its speed along the route and
    ``block`` (B, Q, K, C) whether it is in proposal q's corridor then or within ANTICIPATE_S."""
    b, n_stop = stops.shape
    na = fa["n"]
    if na + n_stop == 0:
        return None
    k = np.arange(n_steps)
    parts = {"centre": [], "near": [], "speed": [], "block": []}
    if na:
        coarse = fa["coarse"]
        jf = np.interp(k, coarse, np.arange(len(coarse)))
        j0 = np.floor(jf).astype(np.int64)
        j1 = np.minimum(j0 + 1, len(coarse) - 1)
        w = (jf - j0)[None, :, None]
        jn = np.where(jf - j0 >= 0.5, j1, j0)
        st = (1.0 - w) * fa["station"][:, j0] + w * fa["station"][:, j1]               # (B, K, A)
        parts["centre"].append(st)
        parts["near"].append(st - fa["half_len"][:, jn])
        parts["speed"].append(fa["v_lon"][:, jn])
        block = fa["block"].copy()               # an agent counts from ANTICIPATE_S before it enters
        for d in range(1, int(round(ANTICIPATE_S / FORECAST_STEP_S)) + 1):
            block[:, :, :-d] |= fa["block"][:, :, d:]
        parts["block"].append(block[:, q_oi][:, :, jn])                                 # (B, Q, K, A)
    if n_stop:
        ok = np.isfinite(stops)
        sp = np.where(ok, stops, -np.inf)[:, None, :].repeat(n_steps, axis=1)           # (B, K, S)
        parts["centre"].append(sp)
        parts["near"].append(sp - STOP_MARGIN_M)
        parts["speed"].append(np.zeros_like(sp))
        parts["block"].append(np.broadcast_to(ok[:, None, None, :], (b, len(q_oi), n_steps, n_stop)))
    return {key: np.concatenate(v, axis=-1) if len(v) > 1 else np.ascontiguousarray(v[0])
            for key, v in parts.items()}


def _explain(collide: bool, cause: str | None, near_goal: bool, v: float, v_cmd: float, offset_m: float) -> str:
    """A one-line rationale of the chosen proposal."""
    if collide:
        return "The car brakes hard because a road user is in its path."
    stopping = v_cmd < 0.05
    if v_cmd < 0.99 * v - 0.005 or stopping:
        if cause == "stop":
            return "The car stops for the light ahead." if stopping else "The car slows down for the light ahead."
        if cause == "agent":
            return ("The car waits behind the road user ahead." if stopping
                    else "The car slows down for the road user ahead.")
        if near_goal:
            return "The car stops at its destination." if stopping else "The car slows down for its destination."
        return "The car slows down for the road ahead."
    if offset_m != 0.0:
        return "The car keeps to one side of its lane to stay clear of a road user."
    if v_cmd > 1.01 * v + 0.005:
        return "The car accelerates because the road ahead is clear."
    return "The car keeps its lane and its speed."
