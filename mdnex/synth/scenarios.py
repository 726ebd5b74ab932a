"""Interactive scenarios of the synthetic world: which scene gets which, and how it is staged.

Each scene of ``mdnex synth`` is assigned one scenario type (:data:`SCENARIO_MIX`, in these
proportions per product) in which the expert's behaviour depends on another road user or a
signal. :func:`stage` picks an ego start that fits the type and returns the actors and
settings the traffic simulation adds (:class:`Staging`). The expert then drives it as the
simulation's careful driver does (IDM with yielding rules): that is the log.

The interaction is placed in scene time (0 = end of the warm-up): scripted movers act from
``gate_s`` (a quarter to two fifths into the scene) and staged stations are chosen where a
free drive reaches them after it; staged pedestrians step out by distance to the ego. The
interaction then sits inside most evaluation windows of the scene rather than in the warm-up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mdnex import constants as C
from mdnex.synth.paths import DrivePath
from mdnex.synth.world import LANE_WIDTH_M, Town

SCENARIO_MIX: dict[str, float] = {
    "lead_brake": 0.125, "cut_in": 0.125, "ped_crosswalk": 0.125, "ped_midblock": 0.125,
    "red_light": 0.125, "unprotected_left": 0.0833, "stopped_vehicle": 0.0833, "stop_sign": 0.0833,
    C.SCENARIO_NOMINAL: 0.125,
}
"""Share of scenes per scenario type (any product); docs/datasets.md documents it."""
assert set(SCENARIO_MIX) == set(C.SCENARIO_TYPES) | {C.SCENARIO_NOMINAL}

CAUSES: dict[str, tuple[str, ...]] = {
    "lead_brake": ("lead",), "cut_in": ("lead",), "stopped_vehicle": ("lead",),
    "ped_crosswalk": ("crosswalk", "lead"), "ped_midblock": ("crosswalk", "lead"),
    "red_light": ("red", "yellow"), "stop_sign": ("stop_sign",), "unprotected_left": ("yield",),
}
"""The ego's speed-limiting reasons (``EgoTrack.reason``) that count as the scenario's interaction
when they refer to the staged actor (``EgoTrack.reason_ref``)."""

JAYWALK_ID0 = 100_000
"""Ids of mid-block crossings (not map crosswalks) start here."""
STAGE_TRIES = 80
STAGED_WARMUP_S = 2.0
"""Staged scenes warm up for 2 s only: the interaction must come on the ego's first lanes, before
any other light or junction can hold it."""


def assign(n: int, rng: np.random.Generator) -> list[str]:
    """Scenario type of each of ``n`` scenes: :data:`SCENARIO_MIX` by largest remainder, shuffled."""
    names = list(SCENARIO_MIX)
    share = np.array([SCENARIO_MIX[k] for k in names])
    share = share / share.sum() * n
    count = np.floor(share).astype(int)
    for k in np.argsort(-(share - count), kind="stable")[: n - int(count.sum())]:
        count[k] += 1
    out = [name for name, c in zip(names, count) for _ in range(int(c))]
    return [out[i] for i in rng.permutation(n)]


@dataclass
class Script:
    """A mover's scripted longitudinal behaviour (scene time [s]).

    ``brake``: from ``t0_s`` brake at ``decel_mps2`` to a stop, hold ``hold_s``, then drive on.
    ``stall``: stand still until ``t0_s``, then drive on. ``cut_in``: pace the ego with its rear
    ``lead_m`` ahead of the ego's front; from ``t0_s``, once that gap is 2..14 m, change
    into the ego's lane (``dst_lane``) over ``change_m`` and then brake at ``decel_mps2`` for ``hold_s``.
    """

    kind: str
    t0_s: float
    decel_mps2: float = 0.0
    hold_s: float = 0.0
    dst_lane: int = -1
    change_m: float = 16.0
    lead_m: float = 5.0                   # cut_in: keeps its rear this far ahead of the ego's front
    pace_mps2: float = 0.0                # cut_in: the pacing acceleration of this step (set by the simulation)
    state: str = "wait"
    until_s: float = 0.0

    def accel(self, t: float, v: float, a_idm: float, dt: float) -> float:
        """The acceleration [m/s^2] this step (``a_idm``: what IDM wants; obstacles keep priority)."""
        if self.kind == "stall":
            return a_idm if t >= self.t0_s else -v / dt
        if self.kind == "brake":
            if self.state == "wait" and t >= self.t0_s:
                self.state = "braking"
            if self.state == "braking":
                if v <= 0.05:
                    self.state, self.until_s = "holding", t + self.hold_s
                else:
                    return min(a_idm, -self.decel_mps2)
            if self.state == "holding":
                if t < self.until_s:
                    return -v / dt
                self.state = "done"
            return a_idm
        # cut_in: cruise, change lanes, then a short firm brake
        if self.state == "wait":
            return min(a_idm, self.pace_mps2)
        if self.state == "braking":
            if t < self.until_s:
                return min(a_idm, -self.decel_mps2)
            self.state = "done"
        return a_idm


@dataclass
class Staging:
    """What the simulation adds to a scene for its scenario."""

    scenario: str
    gate_s: float                          # scripted movers act from this scene time [s]
    movers: list = field(default_factory=list)        # extra mover dicts (traffic.simulate layout) with "script"
    crossers: list = field(default_factory=list)      # (crosswalk-like, speed, start_side_a, trigger_m, careless)
    signal_clock_s: float = 0.0
    keep_lanes: frozenset = frozenset()    # random movers are not placed on these lanes
    ref: int | None = None                 # reason_ref of the interaction (junction / crossing id); None: staged
    midblock: tuple | None = None          # (s0, s1, crossing id) of a mid-block crossing on the ego's path

    def __post_init__(self) -> None:
        if self.scenario not in C.SCENARIO_TYPES:
            raise ValueError(f"Staging: unknown scenario type {self.scenario!r}")


@dataclass(frozen=True)
class MidblockCrossing:
    """A crossing outside the map's crosswalks: from ``a`` to ``b`` (kerb to kerb) [m]."""

    id: int
    a: np.ndarray
    b: np.ndarray
    junction: int = -1


def free_drive(path: DrivePath, s0: float, v0: float, t_end_s: float, a_max: float = 1.6,
               dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(t, s): stations of a free drive along ``path`` (speed profile, no obstacles) from (s0, v0)."""
    n = int(t_end_s / dt) + 1
    s = np.empty(n)
    s[0], v = s0, v0
    for k in range(1, n):
        vl = float(np.interp(s[k - 1], path.s, path.vlim))
        v = min(max(vl, 0.3), v + a_max * dt) if v < vl else max(vl, v - 2.0 * dt)
        s[k] = s[k - 1] + v * dt
    return np.arange(n) * dt, s


def lane_at(path: DrivePath, s: float) -> int:
    return next((lid for lid, a, b in path.lanes if a <= s < b), path.lanes[-1][0])


def connector_after(path: DrivePath, s_stop: float) -> int:
    """Lane id of the junction connector that follows a stop line at ``s_stop``."""
    return next((lid for lid, a, _ in path.lanes if a >= s_stop - 0.5), -1)


def stage(scenario: str, town: Town, ego_lanes: list, changes: dict, ego_path: DrivePath, s_ego: float,
          v_ego: float, warmup_s: float, duration_s: float, rng: np.random.Generator, kinds: dict) -> Staging | None:
    """The staging of ``scenario`` for this ego start, or None when the start does not fit it."""
    out = _stage(scenario, town, ego_lanes, changes, ego_path, s_ego, v_ego, warmup_s, duration_s, rng, kinds)
    if out is not None:  # the lanes the ego changes into stay free as well
        out.keep_lanes = out.keep_lanes | {lc.dst for lc in changes.values()}
    return out


def _stage(scenario, town, ego_lanes, changes, ego_path, s_ego, v_ego, warmup_s, duration_s, rng, kinds):
    gate = float(rng.uniform(0.25, 0.4) * duration_s)
    t, s = free_drive(ego_path, s_ego, v_ego, warmup_s + duration_s)
    t = t - warmup_s                      # scene time

    def station_at(ts: float) -> float:
        return float(np.interp(ts, t, s))

    def time_at(st: float) -> float:
        return float(np.interp(st, s, t))

    s_gate, s_late = station_at(gate), station_at(gate + min(8.0, 0.45 * duration_s))
    if ego_path.length_m < s_late + 80.0:
        return None
    out = Staging(scenario=scenario, gate_s=gate)
    start = town.lanes[ego_lanes[0]]
    if scenario in ("lead_brake", "stopped_vehicle"):
        if scenario == "lead_brake":
            s_m, v_m, fac = s_ego + float(rng.uniform(14.0, 22.0)), v_ego, 0.8
            script = Script("brake", gate + float(rng.uniform(0.0, 1.0)), decel_mps2=float(rng.uniform(5.0, 7.0)),
                            hold_s=float(rng.uniform(2.0, 4.0)))
        else:
            s_m = station_at(gate + float(rng.uniform(2.0, 4.0))) + 12.0
            v_m, fac = 0.0, 1.0
            script = Script("stall", gate + float(rng.uniform(9.0, 12.0)))
            if town.lanes[lane_at(ego_path, s_m)].junction >= 0:
                return None
        kind = "car" if scenario == "lead_brake" or rng.random() < 0.6 else "truck"
        out.movers.append(_mover(kind, ego_lanes, changes, s_m, v_m, fac, script, rng, kinds))
        out.keep_lanes = _lanes_until(ego_path, s_m)
        return out
    if scenario == "cut_in":
        # a car in the adjacent lane paces the ego just ahead of it, then cuts in (on the first lane:
        # STAGED_WARMUP_S keeps the warm-up short)
        nbr = start.left if start.left >= 0 else start.right
        if nbr < 0 or 0 in changes or start.length_m < 100.0:
            return None
        out.gate_s = gate = float(rng.uniform(0.15, 0.25) * duration_s)
        lead_m = float(rng.uniform(4.0, 9.0))
        m = _mover("car", [nbr], None, s_ego + 4.0 + lead_m, v_ego, 1.1, Script(
            "cut_in", gate, decel_mps2=float(rng.uniform(2.5, 4.0)), hold_s=1.5, dst_lane=start.id,
            change_m=float(rng.uniform(14.0, 20.0)), lead_m=lead_m), rng, kinds)
        m["cut_in_lanes"] = [nbr] + list(ego_lanes[1:])
        out.movers.append(m)
        out.keep_lanes = frozenset({nbr}) | _lanes_until(ego_path, s_ego + 120.0)
        return out
    if scenario in ("red_light", "stop_sign", "unprotected_left"):
        control = "stop" if scenario == "stop_sign" else "signal"

        def fits(ss, j, a) -> bool:
            jn = town.junctions[j]
            if not (s_gate <= ss <= s_late and jn.control == control):
                return False
            if scenario != "unprotected_left":
                return True
            shared = [b for b in range(len(jn.approaches)) if b != a and jn.signal.slots[b] == jn.signal.slots[a]]
            return bool(shared) and town.lanes[connector_after(ego_path, ss)].turn == "left"

        # the first stop line ahead: an earlier light would hold the ego somewhere else
        stop = next(((ss, j, a) for ss, j, a in ego_path.stops if ss > s_ego + 5.0), None)
        if stop is None or not fits(*stop):
            return None
        s_stop, jid, app = stop
        jn = town.junctions[jid]
        out.ref = jid
        out.keep_lanes = _lanes_until(ego_path, s_stop)
        if scenario == "stop_sign":
            return out
        t_arr = time_at(s_stop)
        plan = jn.signal
        if scenario == "red_light":
            t_green = t_arr + float(rng.uniform(3.0, 6.0))
        else:
            opp = [b for b in range(len(jn.approaches)) if b != app and plan.slots[b] == plan.slots[app]]
            t_green = t_arr - float(rng.uniform(0.0, 1.5))
            # oncoming traffic queued at the shared red: it pulls away as the ego arrives
            inl = [lid for lid in jn.approaches[opp[0]].in_lanes]
            for k in range(int(rng.integers(2, 4))):
                lane = town.lanes[inl[int(rng.integers(len(inl)))]]
                s_m = lane.length_m - 8.0 - 9.0 * k - float(rng.uniform(0.0, 3.0))
                if s_m < 5.0:
                    break
                m = _mover("car", [lane.id], None, s_m, 0.0, float(rng.uniform(0.95, 1.05)), None, rng, kinds)
                m["first_turn"] = "straight"
                out.movers.append(m)
        # the approach turns green at t_green (scene time): plan time = scene time + clock + offset
        out.signal_clock_s = float(np.mod(plan.green_start(app) - plan.offset_s - t_green, plan.cycle_s))
        return out
    if scenario == "ped_crosswalk":
        # a waiting pedestrian at the first crosswalk ahead; at a signalised junction the ego gets a
        # green on arrival (the pedestrian, not the light, is what it stops for); no all-way stops
        first = next(((ss, j, a) for ss, j, a in ego_path.stops if ss > s_ego + 5.0), None)
        cw = next(((c0, c) for c0, _, c in ego_path.crosswalks if c0 >= s_ego + 25.0), None)
        if cw is None or not (s_gate <= cw[0] <= s_late + 15.0):
            return None
        if first is not None and first[0] < cw[0]:
            ss, jid, app = first
            plan = town.junctions[jid].signal
            if cw[0] - ss > 30.0 or town.junctions[jid].control != "signal":
                return None
            t_green = time_at(ss) - float(rng.uniform(1.0, 3.0))
            out.signal_clock_s = float(np.mod(plan.green_start(app) - plan.offset_s - t_green, plan.cycle_s))
        out.crossers.append((town.crosswalks[cw[1]], float(rng.uniform(1.2, 1.5)), bool(rng.random() < 0.5),
                             float(rng.uniform(4.0, 10.0)), False))
        out.ref = cw[1]
        out.keep_lanes = _lanes_until(ego_path, cw[0])
        return out
    if scenario == "ped_midblock":
        s_j = float(rng.uniform(s_gate, max(s_gate + 1.0, 0.5 * (s_gate + s_late))))
        lid = lane_at(ego_path, s_j)
        lane = town.lanes[lid]
        if lane.junction >= 0 or any(abs(c0 - s_j) < 20.0 for c0, _, _ in ego_path.crosswalks) \
                or any(s_ego < ss <= s_j for ss, _, _ in ego_path.stops):
            return None
        x, y, h, _ = ego_path.at(s_j)
        p, n = np.array([x, y]), np.array([-np.sin(h), np.cos(h)])
        road = town.roads[lane.road]
        k = int(np.argmin(np.hypot(*(road.center - p).T)))
        lat = float(np.dot(p - road.center[k], n))
        right, left = -road.half_width_m - lat, road.half_width_m - lat
        if right > -LANE_WIDTH_M / 2:
            return None
        crossing = MidblockCrossing(JAYWALK_ID0, a=p + n * (right + 0.4), b=p + n * (left - 0.4))
        out.crossers.append((crossing, float(rng.uniform(1.3, 1.7)), True, float(rng.uniform(2.0, 6.0)), True))
        out.ref = crossing.id
        out.midblock = (s_j - 1.5, s_j + 1.5, crossing.id)
        out.keep_lanes = _lanes_until(ego_path, s_j)
        return out
    raise ValueError(f"unknown scenario {scenario!r}")


def _lanes_until(path: DrivePath, s: float) -> frozenset:
    """Lanes of ``path`` that begin before station ``s`` + 20 m (kept free of random traffic, so
    that the staged interaction, not a random queue, is what the ego meets)."""
    return frozenset(lid for lid, a, _ in path.lanes if a < s + 20.0)


def _mover(kind, lanes, changes, s, v, fac, script, rng, kinds) -> dict:
    spec = kinds[kind]     # a mdnex.synth.movers.KindSpec
    return dict(kind=kind, lanes=list(lanes), changes=dict(changes or {}), s=float(s), v=float(v), vcap=spec.vcap_mps,
                size=spec.draw_size(rng), a_max=float(rng.uniform(1.4, 2.0)), b=2.5, T=float(rng.uniform(1.0, 1.4)),
                s0=2.0, fac=float(fac), script=script)


__all__ = ["SCENARIO_MIX", "CAUSES", "Script", "Staging", "MidblockCrossing", "assign", "stage", "free_drive"]
