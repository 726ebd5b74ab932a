"""Traffic simulation at 10 Hz: IDM car following, signals, crossing pedestrians, the ego's plan.

Every mover follows a :class:`DrivePath` with a longitudinal IDM controller whose obstacles are
the agents found on its path ahead, red/yellow stop lines and occupied crosswalks. Signals run
protected per-approach phases plus an exclusive pedestrian phase, so no two streams cross on
green. Pedestrians step onto a crosswalk only when every approaching vehicle can still stop
comfortably. The ego follows a smoothed path (continuous curvature), so its rear axle moves
exactly as a kinematic bicycle with front-wheel angle ``atan(wheelbase * kappa)``.

:func:`simulate` draws the scene's road users (:mod:`mdnex.synth.movers`) and runs them in a
:class:`_Simulation`; agent index 0 is the ego, then the vehicles, parked cars, sidewalk walkers
and crossing pedestrians.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mdnex import constants as C
from mdnex.constants import DEFAULT_REAR_AXLE_TO_CENTER_M, DEFAULT_VEHICLE_LENGTH_M, DEFAULT_VEHICLE_WIDTH_M, DT_S
from mdnex.geometry.se2 import wrap_angle
from mdnex.synth import geom, scenarios
from mdnex.synth.movers import (
    EGO_IDM,
    KIND_BICYCLE,
    KIND_BUS,
    KIND_CAR,
    KIND_EGO,
    KIND_PEDESTRIAN,
    KIND_TRUCK,
    KINDS,
    Crosser,
    EgoStart,
    IdmParams,
    ParkedCar,
    Vehicle,
    Walker,
)
from mdnex.synth.paths import (
    LANE_CHANGE_M,
    DrivePath,
    LaneChange,
    PathBank,
    build_path,
    plan_ego_route,
    random_lane_walk,
)
from mdnex.synth.scenarios import Staging
from mdnex.synth.world import Lane, Town

EGO_SMOOTH_SIGMA_M = 2.0
LOOKAHEAD_M = 60
YELLOW_STOP_DECEL = 3.0
PED_SAFE_DECEL = 2.5
TRAFFIC_MIX = ((KIND_CAR, 0.8), (KIND_TRUCK, 0.12), (KIND_BUS, 0.08))
"""Kinds of the random (non-bicycle) vehicles and their shares."""
ACCEL_LIMITS_MPS2 = ((-7.5, 3.5), (-8.0, 4.0))
"""(lowest, highest) acceleration [m/s^2] of the ego, then of every other vehicle."""


@dataclass(frozen=True)
class SimConfig:
    """What to simulate: scene window [s] after a warm-up, and agent counts near the ego.

    The simulation runs ``slack_s`` longer than warm-up + scene; the scene window starts at the
    first whole second (from the end of the warm-up) at which the ego travels ``min_travel_m``
    within the window, else where it travels farthest, so few scenes sit at a light all along.
    """

    duration_s: float = 20.0
    warmup_s: float = 6.0
    slack_s: float = 8.0
    min_travel_m: float = 30.0
    n_vehicles: int = 30
    n_cyclists: int = 3
    n_walkers: int = 12
    n_crossers: int = 8
    parked_fraction: float = 0.35
    radius_m: float = 150.0

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and self.warmup_s >= 0 and self.slack_s >= 0 and self.radius_m > 20):
            raise ValueError("SimConfig: duration must be positive, warm-up and slack >= 0, radius > 20 m")
        if min(self.n_vehicles, self.n_cyclists, self.n_walkers, self.n_crossers) < 0:
            raise ValueError("SimConfig: agent counts must be >= 0")


@dataclass(frozen=True)
class Track:
    """One agent over the scene window at 10 Hz: box centre (x, y) [m], yaw [rad], speed [m/s]."""

    id: int
    kind: str
    length_m: float
    width_m: float
    height_m: float
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    parked: bool = False


@dataclass(frozen=True)
class EgoTrack:
    """The ego over the scene window: 10 Hz arrays (T,), and 100 Hz arrays in ``hi``
    (t, x, y, yaw, yaw_u (unwrapped), v, a, steer, yaw_rate, s).

    (x, y) is the rear-axle centre in the map frame [m]; steer is the front-wheel angle [rad, left +].
    ``reason`` names what limited the ego's speed at each 10 Hz step (see :mod:`mdnex.synth.explain`).
    """

    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    a: np.ndarray
    steer: np.ndarray
    hi: dict
    path: DrivePath
    s: np.ndarray
    reason: tuple
    reason_kind: tuple
    wheelbase_m: float
    reason_ref: tuple = ()     # per step: agent index (lead), junction id (signal, stop sign, yield) or crossing id


@dataclass(frozen=True)
class SceneSim:
    town: Town
    config: SimConfig
    seed: int
    tracks: tuple
    ego: EgoTrack
    signal_state: np.ndarray       # (T, J, A) colour codes 0 red / 1 yellow / 2 green, -1 no approach
    ped_crossing: np.ndarray       # (T, C) bool: a pedestrian is on crosswalk c
    signal_clock_s: float = 0.0    # signal states = SignalPlan.state(approach, scene time + this [s])
    scenario: str = C.SCENARIO_NOMINAL   # constants.SCENARIO_TYPES or nominal (mdnex.synth.scenarios)
    interaction: np.ndarray | None = None  # (T,) bool: the ego's speed is limited by the staged interaction


@dataclass(frozen=True)
class SceneSetup:
    """What one simulation run starts from (drawn by :func:`simulate`); the crossers carry state."""

    town: Town
    config: SimConfig
    seed: int
    wheelbase_m: float
    ego: EgoStart
    vehicles: tuple[Vehicle, ...]
    parked: tuple[ParkedCar, ...]
    walkers: tuple[Walker, ...]
    crossers: tuple[Crosser, ...]
    staging: Staging | None = None

    def __post_init__(self) -> None:
        if not self.wheelbase_m > 0:
            raise ValueError("SceneSetup: wheelbase must be positive")
        if self.staging is None and any(c.trigger_m is not None for c in self.crossers):
            raise ValueError("SceneSetup: a staged (triggered) crosser needs the staging")


@dataclass(frozen=True)
class _IdmTable:
    """IDM parameters of the ego (index 0) and the vehicles, arrays (1 + M,)."""

    a_max_mps2: np.ndarray
    decel_comf_mps2: np.ndarray
    headway_s: np.ndarray
    gap_min_m: np.ndarray
    speed_factor: np.ndarray

    @classmethod
    def of(cls, params: list[IdmParams]) -> _IdmTable:
        return cls(np.array([p.a_max_mps2 for p in params]), np.array([p.decel_comf_mps2 for p in params]),
                   np.array([p.headway_s for p in params]), np.array([p.gap_min_m for p in params]),
                   np.array([p.speed_factor for p in params]))

    def accel(self, k, v, v0, gap, v_lead):
        """IDM acceleration [m/s^2] of vehicles ``k`` (an index, or ``(slice(None), None)`` for all
        as a column) at speed v, desired speed v0, gap [m] to a leader at v_lead."""
        a_max, t_head, s0 = self.a_max_mps2[k], self.headway_s[k], self.gap_min_m[k]
        v0 = np.maximum(v0, 0.3)
        s_star = s0 + np.maximum(0.0, v * t_head + v * (v - v_lead) / (2 * np.sqrt(a_max * self.decel_comf_mps2[k])))
        return a_max * (1 - (v / v0) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)

    def free(self, k, v, v0):
        """IDM acceleration [m/s^2] on a free road."""
        return self.a_max_mps2[k] * (1 - (v / np.maximum(v0, 0.3)) ** 4)


_ALL = slice(None)
_COL = (slice(None), None)


def simulate(town: Town, config: SimConfig, seed: int, wheelbase_m: float, ego_size=None,
             scenario: str = C.SCENARIO_NOMINAL) -> SceneSim:
    """Run one scene. Deterministic in (town, config, seed, scenario).

    ego_size: (length, width, rear_axle_to_centre) [m] of the ego box; nuScenes Renault Zoe by default.
    scenario: one of :data:`mdnex.constants.SCENARIO_TYPES` (staged by :mod:`mdnex.synth.scenarios`)
    or ``nominal``; a start that fits it is searched, and ``SceneSim.scenario`` says ``nominal``
    when none fits or the staged interaction never reached the ego.
    """
    ego_size = ego_size or (DEFAULT_VEHICLE_LENGTH_M, DEFAULT_VEHICLE_WIDTH_M, DEFAULT_REAR_AXLE_TO_CENTER_M)
    rng = np.random.default_rng([seed, 11])
    road_lanes = [l for l in town.lanes if l.junction < 0 and town.roads[l.road].kind != "bend"
                  and l.length_m > 70]
    if scenario != C.SCENARIO_NOMINAL:
        config = dataclasses.replace(config, warmup_s=min(config.warmup_s, scenarios.STAGED_WARMUP_S))
    total_s = config.warmup_s + config.duration_s
    ego, staging = _plan_ego(town, config, scenario, road_lanes, ego_size, rng)
    ego_xy0 = np.array(ego.path.at(ego.s_m)[:2])
    # the staged movers first, then random traffic off the staged lanes
    vehicles = _staged_vehicles(town, staging, total_s, rng)
    placed = [ego_xy0] + [np.array(m.path.at(m.s_m)[:2]) for m in vehicles]
    keep = staging.keep_lanes if staging else frozenset()
    near = [l for l in road_lanes if np.linalg.norm(l.xy.mean(0) - ego_xy0) < config.radius_m and l.id not in keep]
    vehicles += _random_vehicles(town, config, near, placed, total_s, rng)
    parked = _parked_cars(town, config, ego_xy0, rng)
    walkers = _walkers(town, config, ego_xy0, rng)
    crossers = _crossers(town, config, ego_xy0, staging, rng)
    setup = SceneSetup(town=town, config=config, seed=seed, wheelbase_m=wheelbase_m, ego=ego,
                       vehicles=tuple(vehicles), parked=tuple(parked), walkers=tuple(walkers),
                       crossers=tuple(crossers), staging=staging)
    return _Simulation(setup).run()


def _plan_ego(town: Town, config: SimConfig, scenario: str, road_lanes: list[Lane], ego_size,
              rng: np.random.Generator) -> tuple[EgoStart, Staging | None]:
    """The ego's route, start and (for a staged scenario) the staging, re-drawn until they fit."""
    total_s = config.warmup_s + config.duration_s
    staging = None
    for _ in range(scenarios.STAGE_TRIES if scenario != C.SCENARIO_NOMINAL else 1):
        start = road_lanes[int(rng.integers(len(road_lanes)))]
        ego_lanes, changes = plan_ego_route(town, start.id, 20.0 * total_s + 200, rng)
        hi_s = 15.0 if scenario == "cut_in" else max(6.0, start.length_m - 60.0)
        s_ego = float(rng.uniform(5.0, hi_s))
        ego_path = build_path(town, ego_lanes, changes, smooth_sigma_m=EGO_SMOOTH_SIGMA_M, step_m=0.25)
        v_ego = float(min(ego_path.vlim[int(s_ego / 0.25)], 7.0) * rng.uniform(0.5, 1.0))
        if scenario == C.SCENARIO_NOMINAL:
            break
        staging = scenarios.stage(scenario, town, ego_lanes, changes, ego_path, s_ego, v_ego, config.warmup_s,
                                  config.duration_s, rng, KINDS)
        if staging is not None:
            break
    length_m, width_m, rear_to_centre_m = ego_size
    return EgoStart(lanes=tuple(ego_lanes), changes=changes, path=ego_path, s_m=s_ego, speed_mps=v_ego,
                    length_m=length_m, width_m=width_m, rear_to_centre_m=rear_to_centre_m), staging


def _staged_vehicles(town: Town, staging: Staging | None, total_s: float, rng: np.random.Generator) -> list[Vehicle]:
    """The staging's movers on their paths; one given a single lane drives on at random from it."""
    out = []
    for m in (staging.movers if staging else ()):
        lanes = m["lanes"] if m["changes"] or len(m["lanes"]) > 1 else random_lane_walk(
            town, m["lanes"][0], 14.0 * total_s + 100, rng, first_turn=m.get("first_turn"))
        out.append(Vehicle(kind=m["kind"], path=build_path(town, lanes, m["changes"], vmax_mps=m["vcap"]),
                           s_m=m["s"], speed_mps=m["v"], size=m["size"],
                           idm=IdmParams(m["a_max"], m["b"], m["T"], m["s0"], m["fac"]), script=m["script"],
                           cut_in_lanes=tuple(m.get("cut_in_lanes", ())), vcap_mps=m["vcap"]))
    return out


def _random_vehicles(town: Town, config: SimConfig, near: list[Lane], placed: list, total_s: float,
                     rng: np.random.Generator) -> list[Vehicle]:
    """Bicycles on kerb lanes, then cars, trucks and buses, at least 18 / 16 m from anyone ``placed``."""
    kinds = [k for k, _ in TRAFFIC_MIX]
    probs = np.array([p for _, p in TRAFFIC_MIX])
    out = []
    for n, bike in ((config.n_cyclists, True), (config.n_vehicles, False)):  # bikes first: kerb lanes fill up
        tries = 0
        count = 0
        while count < n and tries < n * 30:
            tries += 1
            lane = near[int(rng.integers(len(near)))]
            if bike and lane.index != 0:
                continue
            s0 = float(rng.uniform(8.0, lane.length_m - 12.0))
            p = geom.interp_xy(s0, lane.s, lane.xy)
            pa = np.asarray(placed)
            if np.hypot(pa[:, 0] - p[0], pa[:, 1] - p[1]).min() < (18.0 if bike else 16.0):
                continue
            kind = KIND_BICYCLE if bike else kinds[int(rng.choice(len(kinds), p=probs))]
            out.append(_random_vehicle(town, kind, lane.id, s0, total_s, rng))
            placed.append(p)
            count += 1
    return out


def _random_vehicle(town: Town, kind: str, lane_id: int, s0: float, total_s: float,
                    rng: np.random.Generator) -> Vehicle:
    """A vehicle of ``kind`` at station s0 [m] of a random walk from ``lane_id``, at the path's speed (<= 8 m/s)."""
    spec = KINDS[kind]
    path = build_path(town, random_lane_walk(town, lane_id, 14.0 * total_s + 100, rng), vmax_mps=spec.vcap_mps)
    size = spec.draw_size(rng)
    idm = IdmParams(a_max_mps2=float(rng.uniform(1.2, 2.0)), decel_comf_mps2=2.5,
                    headway_s=float(rng.uniform(1.0, 1.6)), gap_min_m=2.0, speed_factor=float(rng.uniform(0.9, 1.05)))
    return Vehicle(kind=kind, path=path, s_m=s0, speed_mps=float(min(path.vlim[int(s0 / 0.5)], 8.0)), size=size,
                   idm=idm)


def _parked_cars(town: Town, config: SimConfig, ego_xy0: np.ndarray, rng: np.random.Generator) -> list[ParkedCar]:
    """Cars on a random ``parked_fraction`` of the parking spots within ``radius_m`` of the ego."""
    spots = town.parking_spots
    d_sp = np.linalg.norm(spots[:, :2] - ego_xy0, axis=1) if len(spots) else np.zeros(0)
    sel = np.nonzero((d_sp < config.radius_m) & (rng.random(len(spots)) < config.parked_fraction))[0]
    return [ParkedCar(x_m=spots[i, 0], y_m=spots[i, 1], yaw_rad=spots[i, 2], size=KINDS[KIND_CAR].draw_size(rng))
            for i in sel]


def _walkers(town: Town, config: SimConfig, ego_xy0: np.ndarray, rng: np.random.Generator) -> list[Walker]:
    """``n_walkers`` pedestrians on sidewalk paths whose centre is within ``radius_m`` of the ego."""
    walk_paths = [p for p in town.sidewalk_paths if np.linalg.norm(p.mean(0) - ego_xy0) < config.radius_m]
    out = []
    for _ in range(config.n_walkers if walk_paths else 0):
        p = walk_paths[int(rng.integers(len(walk_paths)))]
        out.append(Walker(xy_m=p, s_m=geom.arc_length(p), u0=float(rng.random()),
                          speed_mps=float(rng.uniform(1.1, 1.6)), size=KINDS[KIND_PEDESTRIAN].draw_size(rng)))
    return out


def _crossers(town: Town, config: SimConfig, ego_xy0: np.ndarray, staging: Staging | None,
              rng: np.random.Generator) -> list[Crosser]:
    """The staged crossing pedestrians first, then ``n_crossers`` on random crosswalks near the ego."""
    staged = staging.crossers if staging else ()
    staged_cw = {c.id for c, *_ in staged}
    near_cw = [c for c in town.crosswalks if np.linalg.norm(c.polygon.mean(0) - ego_xy0) < config.radius_m * 0.8
               and c.id not in staged_cw]
    rng.shuffle(near_cw)
    # (crosswalk, speed, ready time, start side a, trigger, careless); the sizes are drawn after all of them
    plans = [(c, speed, np.inf, at_a, trig, careless) for c, speed, at_a, trig, careless in staged]
    plans += [(c, float(rng.uniform(1.2, 1.5)), float(rng.uniform(0, 12)), bool(rng.random() < 0.5), None, False)
              for c in near_cw[:config.n_crossers]]
    return [Crosser(crosswalk=c, speed_mps=speed, t_ready_s=t_ready, at_a=at_a,
                    size=KINDS[KIND_PEDESTRIAN].draw_size(rng), trigger_m=trig, careless=careless)
            for c, speed, t_ready, at_a, trig, careless in plans]


class _Simulation:
    """One run of a :class:`SceneSetup`: state arrays over agents (ego, vehicles, parked cars,
    walkers, crossers), stepped at 10 Hz by :meth:`run`; (x, y) box centres [m], yaw [rad], speed [m/s]."""

    def __init__(self, setup: SceneSetup) -> None:
        self.setup, self.town, self.config, self.staging = setup, setup.town, setup.config, setup.staging
        self.crossers = setup.crossers
        self.clock_s = setup.staging.signal_clock_s if setup.staging else 0.0
        self.scripts = [(1 + k, m.script, m) for k, m in enumerate(setup.vehicles) if m.script is not None]
        self.n_scene = int(round(self.config.duration_s / DT_S)) + 1
        self.warm = int(round(self.config.warmup_s / DT_S))
        self.n_steps = self.warm + self.n_scene + int(round(self.config.slack_s / DT_S))
        self.n_mov = len(setup.vehicles)
        # first agent index of the parked cars, the walkers and the crossers
        self.i_parked = 1 + self.n_mov
        self.i_walk = self.i_parked + len(setup.parked)
        self.i_cross = self.i_walk + len(setup.walkers)
        self.n_all = self.i_cross + len(setup.crossers)
        self._init_agents()
        self._init_history()

    def _init_agents(self) -> None:
        """Sizes, kinds, IDM parameters, path states and poses of all agents."""
        su, ego = self.setup, self.setup.ego
        self.sizes = ([m.size for m in su.vehicles] + [p.size for p in su.parked] + [w.size for w in su.walkers]
                      + [c.size for c in su.crossers])     # agents 1..
        self.L = np.array([ego.length_m] + [b.length_m for b in self.sizes])
        self.W = np.array([ego.width_m] + [b.width_m for b in self.sizes])
        self.kinds = ([KIND_EGO] + [m.kind for m in su.vehicles] + [KIND_CAR] * len(su.parked)
                      + [KIND_PEDESTRIAN] * (self.n_all - self.i_walk))
        self.s = np.array([ego.s_m] + [m.s_m for m in su.vehicles])
        self.v = np.array([ego.speed_mps] + [m.speed_mps for m in su.vehicles])
        self.idm = _IdmTable.of([EGO_IDM] + [m.idm for m in su.vehicles])
        self.v0 = np.zeros(1 + self.n_mov)     # desired speeds of the current step [m/s]
        self.front = np.array([ego.rear_to_centre_m + ego.length_m / 2] + [m.size.length_m / 2 for m in su.vehicles])
        self.paths = [ego.path] + [m.path for m in su.vehicles]
        self.changes = dict(ego.changes)       # the ego's lane changes, postponed while the target lane is taken
        self.active = np.ones(1 + self.n_mov, bool)
        self.px, self.py, self.pyaw = np.zeros(self.n_all), np.zeros(self.n_all), np.zeros(self.n_all)
        self.pv = np.zeros(self.n_all)
        for k, p in enumerate(su.parked):
            i = self.i_parked + k
            self.px[i], self.py[i], self.pyaw[i] = p.x_m, p.y_m, p.yaw_rad
        self.bank = PathBank(self.paths)
        # agents a vehicle can meet on its path: movers and crossing pedestrians (parked cars and
        # sidewalk walkers stay off the lanes)
        self.det = np.concatenate([np.arange(1 + self.n_mov), np.arange(self.i_cross, self.n_all)]).astype(int)
        self.ext = np.clip(self.L[self.det] / 2 - self.W[self.det] / 2, 0.0, None)
        thr = self.W[:1 + self.n_mov, None] / 2 + self.W[self.det][None, :] / 2 + 0.45
        self.thr2 = np.tile(thr * thr, (1, 3)).astype(np.float32)
        self.look = np.arange(0, LOOKAHEAD_M + 1, 2.0)
        (lo_ego, hi_ego), (lo, hi) = ACCEL_LIMITS_MPS2
        self.acc_lo = np.full(1 + self.n_mov, lo)
        self.acc_lo[0] = lo_ego
        self.acc_hi = np.full(1 + self.n_mov, hi)
        self.acc_hi[0] = hi_ego

    def _init_history(self) -> None:
        """Per-step records, the signal states and the sidewalk walkers' poses (independent of everyone)."""
        n_steps, town = self.n_steps, self.town
        self.hist = np.zeros((n_steps, self.n_all, 4))
        self.valid_hist = np.ones((n_steps, self.n_all), bool)
        self.s_hist = np.zeros(n_steps)
        self.a_hist = np.zeros(n_steps)
        self.reasons: list[tuple] = []          # the ego's (reason, lead kind, reference) per step
        self.t_all = (np.arange(n_steps) - self.warm) * DT_S
        max_app = max((len(j.approaches) for j in town.junctions), default=1)
        self.sig_hist = -np.ones((n_steps, len(town.junctions), max_app), np.int8)
        for j in town.junctions:
            if j.control == "signal":
                na = len(j.approaches)
                self.sig_hist[:, j.id, :na] = j.signal.state(np.arange(na)[None, :], self.t_all[:, None] + self.clock_s)
        self.cw_hist = np.zeros((n_steps, len(town.crosswalks)), bool)
        self.walk_pose = np.array([w.poses(n_steps) for w in self.setup.walkers]).reshape(-1, 3, n_steps)
        self.walk_speed = np.array([w.speed_mps for w in self.setup.walkers], float)
        self.committed: set = set()
        self.arrive: dict = {}      # (vehicle, stop station) -> (arrival time, junction) at an all-way stop
        self.granted: dict = {}     # (vehicle, stop station) -> (junction, station where it has cleared the box)
        self.passed: set = set()
        self.stop_first: dict = {}  # vehicle -> (its path, index of the first stop line not yet left behind)

    def run(self) -> SceneSim:
        """Simulate warm-up, scene and slack, and cut the scene window out."""
        for step in range(self.n_steps):
            self._step(step)
        return self._scene()

    def _step(self, step: int) -> None:
        """Place everyone, record the step, then choose each vehicle's acceleration and integrate."""
        t = (step - self.warm) * DT_S
        self._place_agents(step)
        occupied = self._move_crossers(step, t)
        for i, sc, m in self.scripts:
            if sc.kind == "cut_in" and self.active[i]:
                self._cut_in(i, sc, m, t)
        busy = self._busy_junctions()
        self.hist[step, :, 0], self.hist[step, :, 1], self.hist[step, :, 2], self.hist[step, :, 3] = \
            self.px, self.py, self.pyaw, self.pv
        self.valid_hist[step, :1 + self.n_mov] = self.active
        self.s_hist[step] = self.s[0]
        acc, reason = self._follow_accel()
        nxt = _next_stops(self.town, self.paths, self.s, self.front, self.active)
        for i in range(1 + self.n_mov):
            if not self.active[i]:
                continue
            for a_c, w_c, ref in self._rule_stops(i, step, t, nxt, busy, occupied):
                if a_c < acc[i]:
                    acc[i] = a_c
                    if i == 0:
                        reason = (w_c, "", ref)
        for i, sc, _ in self.scripts:
            if self.active[i]:
                acc[i] = sc.accel(t, float(self.v[i]), float(acc[i]), DT_S)
        self.reasons.append(reason)
        self._integrate(step, acc)

    def _place_agents(self, step: int) -> None:
        """Poses of the vehicles from their stations and of the sidewalk walkers at this step."""
        n = 1 + self.n_mov
        x, y, h = self.bank.gather(self.s[:, None])
        h = h[:, 0]
        self.px[:n] = x[:, 0]
        self.py[:n] = y[:, 0]
        # ego (x, y) is the rear axle; its box centre is ahead of it
        self.px[0] += np.cos(h[0]) * self.setup.ego.rear_to_centre_m
        self.py[0] += np.sin(h[0]) * self.setup.ego.rear_to_centre_m
        self.pyaw[:n], self.pv[:n] = h, self.v
        walk = slice(self.i_walk, self.i_cross)
        self.px[walk], self.py[walk], self.pyaw[walk] = self.walk_pose[:, :, step].T
        self.pv[walk] = self.walk_speed

    def _move_crossers(self, step: int, t: float) -> set:
        """Advance the crossing pedestrians; returns the ids of the occupied crosswalks."""
        for c in self.crossers:
            if c.crossing:
                c.advance(t)
            elif self._may_cross(c, t):
                c.crossing = True
        for k, c in enumerate(self.crossers):
            i = self.i_cross + k
            xy, self.pyaw[i] = c.pose()
            self.px[i], self.py[i] = xy
            self.pv[i] = c.speed_mps if c.crossing else 0.0
        occupied = {c.crosswalk.id for c in self.crossers if c.crossing}
        for cid in occupied:
            if cid < len(self.town.crosswalks):
                self.cw_hist[step, cid] = True
        return occupied

    def _may_cross(self, c: Crosser, t: float) -> bool:
        """A waiting pedestrian steps out: it is ready, the walk phase is not ending and no vehicle
        is on the crossing or too close to stop comfortably (a waiting car also holds it back)."""
        if c.trigger_m is not None:
            # by distance only: the crossing was chosen where the ego arrives after the gate
            if not self._ego_within_trigger(c):
                return False
            if c.careless:
                return True
        elif t < c.t_ready_s:
            return False
        jid = c.crosswalk.junction
        jn = self.town.junctions[jid] if jid >= 0 else None
        if jn is not None and jn.control == "signal" and jn.signal.ped_s > 0 \
                and jn.signal.ped_time_left(t + self.clock_s) < 3.0:
            return False
        # every (vehicle, crossing interval) on this crosswalk; a staged pedestrian watches the ego only
        idx, c0, c1 = c.events_on(self.paths)
        keep = self.active[idx] & ((idx == 0) if c.trigger_m is not None else True)
        idx, c0, c1 = idx[keep], c0[keep], c1[keep]
        gap = c0 - (self.s[idx] + self.front[idx])
        threat = (-(c1 - c0) - 2 * self.front[idx] - 1.0 < gap) & (gap < self.v[idx] ** 2 / (2 * PED_SAFE_DECEL) + 6.0)
        return not threat.any()

    def _ego_within_trigger(self, c: Crosser) -> bool:
        """The ego is ahead of the staged crossing by less than its comfortable stopping distance + trigger_m."""
        mid = self.staging.midblock
        if mid is not None and c.crosswalk.id == mid[2]:
            starts = [mid[0]]
        else:
            starts = [a for a, _, cw in self.paths[0].crosswalks if cw == c.crosswalk.id]
        head = self.s[0] + self.front[0]
        return any(0.0 < c0 - head <= self.v[0] ** 2 / (2 * PED_SAFE_DECEL) + 6.0 + c.trigger_m for c0 in starts)

    def _cut_in(self, i: int, sc: scenarios.Script, m: Vehicle, t: float) -> None:
        """A staged cut-in: pace the ego, then change into its lane once the rear gap is 2..14 m."""
        s, v = self.s, self.v
        gap = s[i] - self.L[i] / 2 - (s[0] + self.front[0])
        if sc.state == "wait":
            v_target = max(0.0, v[0] + 1.0 * (sc.lead_m - gap))
            sc.pace_mps2 = float(np.clip(2.0 * (v_target - v[i]), -3.0, 3.0))
            lane_end = self.paths[i].lanes[0][2]
            late = s[i] + sc.change_m + 12.0 >= lane_end
            if (t >= sc.t0_s or late) and 2.0 <= gap <= 14.0 and s[i] + sc.change_m + 5.0 < lane_end:
                lanes = list(m.cut_in_lanes)
                lc = LaneChange(lanes[0], sc.dst_lane, float(s[i]) + 0.5, sc.change_m)
                self._set_path(i, build_path(self.town, lanes, {0: lc}, vmax_mps=m.vcap_mps))
                sc.state, sc.until_s = "changing", float(s[i]) + 0.5 + sc.change_m
        elif sc.state == "changing" and s[i] >= sc.until_s:
            sc.state, sc.until_s = "braking", t + sc.hold_s

    def _set_path(self, i: int, path: DrivePath) -> None:
        """Vehicle i drives a rebuilt path from now on."""
        self.paths[i] = path
        self.bank.replace(i, path)

    def _busy_junctions(self) -> set:
        """All-way stops busy with a vehicle they let go that has not cleared its connector yet."""
        busy = set()
        for key, (jid, release) in list(self.granted.items()):
            if self.active[key[0]] and self.s[key[0]] - self.L[key[0]] < release:
                busy.add(jid)
            else:
                del self.granted[key]
        return busy

    def _follow_accel(self) -> tuple[np.ndarray, tuple]:
        """Accelerations (1 + M,) [m/s^2] on the free road or behind the first agent found on each
        vehicle's path ahead, and the ego's (reason, lead kind, reference) for it."""
        any_hit, gap, hdg = self._path_hits()
        det, v, idm = self.det, self.v, self.idm
        lead_v = np.maximum(0.0, self.pv[det][None, :] * np.cos(self.pyaw[det][None, :] - hdg))
        use = any_hit & (gap >= -1.0)
        vlim_now = self.bank.vlim_at(self.s)
        self.v0 = v0 = idm.speed_factor * vlim_now
        a_lead = idm.accel(_COL, v[:, None], v0[:, None], gap, lead_v)
        a_lead = np.where(use, a_lead, np.inf)
        j_lead = np.argmin(a_lead, axis=1)
        acc = np.minimum(idm.free(_ALL, v, v0), a_lead[np.arange(1 + self.n_mov), j_lead])
        if a_lead[0, j_lead[0]] <= idm.free(0, v[0], v0[0]):
            return acc, ("lead", self.kinds[det[j_lead[0]]], int(det[j_lead[0]]))
        if vlim_now[0] < _posted(self.town, self.paths[0], self.s[0]) - 0.5:
            return acc, ("curve", "", -1)
        return acc, ("free", "", -1)

    def _path_hits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Agents on each vehicle's path ahead (vectorised over vehicles x points x agents): per
        (vehicle, agent) whether it is hit, the gap to it [m] and the path heading there [rad]."""
        det, n_veh = self.det, 1 + self.n_mov
        ax_, ay_, ah_ = self.bank.gather(self.s[:, None] + self.look[None, :])
        # an agent is its centre and the two ends of its length axis (float32: this is the hot path)
        cxy = np.cos(self.pyaw[det]) * self.ext, np.sin(self.pyaw[det]) * self.ext
        qx = np.concatenate([self.px[det], self.px[det] - cxy[0], self.px[det] + cxy[0]]).astype(np.float32)
        qy = np.concatenate([self.py[det], self.py[det] - cxy[1], self.py[det] + cxy[1]]).astype(np.float32)
        ax32, ay32 = ax_.astype(np.float32), ay_.astype(np.float32)
        # (ax - qx) ** 2 + (ay - qy) ** 2, the same float32 operations, in place
        d2 = np.subtract(ax32[:, :, None], qx[None, None, :])
        np.square(d2, out=d2)
        dy = np.subtract(ay32[:, :, None], qy[None, None, :])
        np.square(dy, out=dy)
        d2 += dy
        hit = (d2 < self.thr2[:, None, :]).reshape(len(self.s), len(self.look), 3, len(det)).any(2)
        hit[np.arange(n_veh), :, np.arange(n_veh)] = False
        alive = np.concatenate([self.active, np.ones(len(self.crossers), bool)])
        hit &= alive[None, None, :]
        hit[~self.active] = False
        kfirst = np.argmax(hit, axis=1)
        gap = self.look[kfirst] - self.front[:, None]
        return hit.any(1), gap, np.take_along_axis(ah_, kfirst, axis=1)

    def _halt(self, i: int, gap_m: float, margin_m: float = 0.5) -> float:
        """IDM acceleration of vehicle i to stop ``margin_m`` short of its standstill gap behind a
        line ``gap_m`` ahead of its front."""
        return self.idm.accel(i, self.v[i], self.v0[i], gap_m + self.idm.gap_min_m[i] - margin_m, 0.0)

    def _rule_stops(self, i: int, step: int, t: float, nxt: dict, busy: set, occupied: set) -> list:
        """(acceleration, reason, reference) of each rule that holds vehicle i this step: a stop
        line, occupied crosswalks and, for the ego, a lane change it waits for."""
        out = []
        head = self.s[i] + self.front[i]
        stop = self._stop_line(i, step, t, nxt, busy, head)
        if stop is not None:
            out.append(stop)
        if occupied:
            cws = self.paths[i].crosswalks
            if i == 0 and self.staging is not None and self.staging.midblock is not None:
                cws = cws + (self.staging.midblock,)
            elif occupied.isdisjoint(_crosswalk_ids(self.paths[i])):
                cws = ()
            for c0, _, cw in cws:
                if cw not in occupied:
                    continue
                g = c0 - 1.0 - head
                if g <= LOOKAHEAD_M and g > -0.8:
                    out.append((self._halt(i, g), "crosswalk", cw))
        if i == 0:
            wait = self._lane_change_wait()
            if wait is not None:
                out.append(wait)
        return out

    def _stop_line(self, i: int, step: int, t: float, nxt: dict, busy: set, head=None) -> tuple | None:
        """The first stop line ahead within the look-ahead: red / yellow (unless too close to stop
        comfortably), a left turn yielding on a shared green, or an all-way stop. ``head``: the
        station of vehicle i's front, ``s[i] + front[i]`` (computed here when not given)."""
        if head is None:
            head = self.s[i] + self.front[i]
        path = self.paths[i]
        stops = path.stops
        # stations only grow, so a line once left behind (g < -0.5) stays behind: skip those
        first = self.stop_first.get(i)
        k = first[1] if first is not None and first[0] is path else 0
        while k < len(stops) and stops[k][0] - head < -0.5:
            k += 1
        self.stop_first[i] = (path, k)
        for s_stop, jid, app in stops[k:]:
            g = s_stop - head
            if g < -0.5:
                continue
            if g > LOOKAHEAD_M:
                return None
            if self.town.junctions[jid].control == "stop":
                return self._all_way_stop(i, s_stop, jid, g, t, busy)
            col = int(self.sig_hist[step, jid, app])
            if col == 0 or (col == 1 and g > self.v[i] ** 2 / (2 * YELLOW_STOP_DECEL)):
                return self._halt(i, g), "red" if col == 0 else "yellow", jid
            if _must_yield(self.town, i, jid, app, nxt, self.v):
                return self._halt(i, g), "yield", jid
            return None
        return None

    def _all_way_stop(self, i: int, s_stop: float, jid: int, g: float, t: float, busy: set) -> tuple | None:
        """Hold at an all-way stop until 1 s after stopping, first come first served, one at a time."""
        key = (i, round(s_stop, 2))
        if key in self.passed:
            return None
        if g < 2.0 and self.v[i] < 0.3:
            self.arrive.setdefault(key, (t, jid))
        mine = self.arrive.get(key)
        if mine is not None and t - mine[0] >= 1.0 and jid not in busy:
            first = min((a_t, k_) for k_, (a_t, j_) in self.arrive.items() if j_ == jid and self.active[k_[0]])
            if first[1] == key:
                release = next((b_ for _, a_, b_ in self.paths[i].lanes if a_ >= s_stop - 0.5), s_stop + 30.0)
                self.granted[key] = (jid, release)
                self.passed.add(key)
                busy.add(jid)
                del self.arrive[key]
                return None
        return self._halt(i, g), "stop_sign", jid

    def _lane_change_wait(self) -> tuple | None:
        """The ego's next lane change: committed once the target lane is free, else postponed by
        5 m while the lane allows, else the ego waits 9 m before its start."""
        for idx, lc in list(self.changes.items()):
            if idx in self.committed:
                continue
            if self.s[0] < lc.s_start - 12.0:
                return None
            if self._lane_gap_free(lc):
                self.committed.add(idx)
                return None
            if lc.s_start + 5.0 + LANE_CHANGE_M <= _lane_end_station(self.paths[0], lc.src) - 30.0:
                self.changes[idx] = LaneChange(lc.src, lc.dst, lc.s_start + 5.0)
                self._set_path(0, build_path(self.town, list(self.setup.ego.lanes), self.changes,
                                             smooth_sigma_m=EGO_SMOOTH_SIGMA_M, step_m=0.25))
                return None
            return self._halt(0, lc.s_start - 9.0 - self.s[0], margin_m=0.0), "lane_change_wait", -1
        return None

    def _lane_gap_free(self, lc: LaneChange) -> bool:
        """No other vehicle within 2.6 m of the target lane from 22 m behind the ego to 15 m past the change."""
        dst = self.town.lanes[lc.dst]
        path = self.paths[0]
        seg0 = next((a for lid, a, b in path.lanes if lid == lc.src), 0.0)
        i0 = max(0, int((self.s[0] - seg0 - 22.0) / 0.5))
        i1 = min(len(dst.xy), int((lc.s_start - seg0 + lc.length_m + 15.0) / 0.5))
        if i1 <= i0:
            return True
        pts = dst.xy[i0:i1]
        idx = np.nonzero(self.active[1:])[0] + 1
        if not len(idx):
            return True
        d = np.hypot(pts[:, None, 0] - self.px[None, idx], pts[:, None, 1] - self.py[None, idx])
        return bool(d.min() > 2.6)

    def _integrate(self, step: int, acc: np.ndarray) -> None:
        """Clip the accelerations and advance stations and speeds one step (a stop within it ends at v = 0)."""
        s, v = self.s, self.v
        acc = np.where(self.active, np.clip(acc, self.acc_lo, self.acc_hi), 0.0)
        v_new = v + acc * DT_S
        stop = v_new < 0
        ds = np.where(stop, v ** 2 / np.maximum(-2 * acc, 1e-9), (v + np.maximum(v_new, 0)) / 2 * DT_S)
        acc = np.where(stop, -v / DT_S, acc)
        self.a_hist[step] = acc[0]
        self.s = s + ds
        self.v = np.maximum(v_new, 0.0)
        for i in range(1, 1 + self.n_mov):
            if self.s[i] > self.paths[i].length_m - 1.0:
                self.active[i] = False

    def _interaction_steps(self) -> np.ndarray:
        """(n_steps,) bool: the ego's speed was limited by the staged interaction."""
        staging = self.staging
        if staging is None:
            return np.zeros(len(self.reasons), bool)
        kinds = scenarios.CAUSES[staging.scenario]
        staged = ({i for i, _, _ in self.scripts} if staging.scenario in ("lead_brake", "cut_in", "stopped_vehicle")
                  else set())
        if staging.scenario.startswith("ped_"):
            # staged crossers come first among the crossing pedestrians
            staged = set(range(self.i_cross, self.i_cross + len(staging.crossers)))
        out = np.zeros(len(self.reasons), bool)
        for k, (r, _, ref) in enumerate(self.reasons):
            if r not in kinds:
                continue
            if r == "lead":
                out[k] = ref in staged
            elif staging.ref is not None:
                out[k] = ref == staging.ref
            else:
                out[k] = True
        if staging.scenario == "lead_brake":  # following only counts once it brakes
            out &= self.t_all >= min(sc.t0_s for _, sc, _ in self.scripts)
        return out

    def _window_start(self, cause: np.ndarray) -> int:
        """First step of the scene window: the interaction two fifths into it, so most evaluation
        windows of the scene hold it; else the first whole second from which the ego travels
        ``min_travel_m``, else the one from which it travels farthest."""
        starts = np.arange(self.warm, self.n_steps - self.n_scene + 1, int(round(1.0 / DT_S)))
        if cause.any():
            centre = float(np.mean(np.nonzero(cause)[0]))
            return int(starts[int(np.argmin(np.abs(starts + 0.4 * self.n_scene - centre)))])
        travel = self.s_hist[starts + self.n_scene - 1] - self.s_hist[starts]
        ok = np.nonzero(travel >= self.config.min_travel_m)[0]
        return int(starts[ok[0]] if len(ok) else starts[int(np.argmax(travel))])

    def _scene(self) -> SceneSim:
        """The scene window's tracks, ego track, signal and crosswalk states."""
        cause = self._interaction_steps()
        k0 = self._window_start(cause)
        sl = slice(k0, k0 + self.n_scene)
        reason, reason_kind, reason_ref = zip(*self.reasons[sl])
        ego = _ego_track(self.paths[0], self.s_hist[sl], self.hist[sl, 0, 3], self.a_hist[sl],
                         self.setup.wheelbase_m, (reason, reason_kind, reason_ref))
        window_cause = cause[sl]
        staging = self.staging
        scenario = staging.scenario if staging is not None and window_cause.any() else C.SCENARIO_NOMINAL
        tracks = tuple(Track(id=i, kind=self.kinds[i], length_m=float(self.L[i]), width_m=float(self.W[i]),
                             height_m=float(self.sizes[i - 1].height_m), x=self.hist[sl, i, 0].copy(),
                             y=self.hist[sl, i, 1].copy(), yaw=wrap_angle(self.hist[sl, i, 2]),
                             speed=self.hist[sl, i, 3].copy(), valid=self.valid_hist[sl, i].copy(),
                             parked=self.i_parked <= i < self.i_walk)
                       for i in range(1, self.n_all))
        return SceneSim(town=self.town, config=self.config, seed=self.setup.seed, tracks=tracks, ego=ego,
                        signal_state=self.sig_hist[sl].copy(), ped_crossing=self.cw_hist[sl].copy(),
                        signal_clock_s=self.clock_s + (k0 - self.warm) * DT_S,
                        scenario=scenario, interaction=window_cause if scenario != C.SCENARIO_NOMINAL
                        else np.zeros(self.n_scene, bool))


YIELD_GAP_S = 4.5           # a left turn waits while oncoming traffic is closer than this [s] (+ 8 m)


def _stop_table(town: Town, path: DrivePath) -> list:
    """(s_stop, junction, approach, turn, s_clear) per signal/stop line of a path; cached on the path."""
    tab = getattr(path, "_stop_table", None)
    if tab is None:
        tab = []
        for s_stop, jid, app in path.stops:
            conn = next(((lid, b) for lid, a, b in path.lanes if a >= s_stop - 0.5), (-1, s_stop + 30.0))
            tab.append((s_stop, jid, app, town.lanes[conn[0]].turn if conn[0] >= 0 else "", conn[1]))
        object.__setattr__(path, "_stop_table", tab)
    return tab


def _crosswalk_ids(path: DrivePath) -> frozenset:
    """Ids of the crosswalks a path crosses; cached on the path."""
    ids = getattr(path, "_crosswalk_ids", None)
    if ids is None:
        ids = frozenset(cw for _, _, cw in path.crosswalks)
        object.__setattr__(path, "_crosswalk_ids", ids)
    return ids


def _next_stops(town: Town, paths, s, front, active) -> dict:
    """vehicle -> (junction, approach, gap to the stop line [m], turn) of the junction it is
    approaching (within the look-ahead) or crossing."""
    out = {}
    for i, p in enumerate(paths):
        if not active[i]:
            continue
        head = s[i] + front[i]
        for s_stop, jid, app, turn, s_clear in _stop_table(town, p):
            if head < s_clear and s_stop - head <= LOOKAHEAD_M:
                out[i] = (jid, app, s_stop - head, turn)
                break
    return out


def _must_yield(town: Town, i: int, jid: int, app: int, nxt: dict, v) -> bool:
    """A left turn on a shared (permissive) green waits for oncoming through and right-turning traffic."""
    me = nxt.get(i)
    plan = town.junctions[jid].signal
    if me is None or me[3] != "left" or not plan.permissive:
        return False
    opp = {b for b in range(len(plan.slots)) if b != app and plan.slots[b] == plan.slots[app]}
    for j, (jj, b, gap, turn) in nxt.items():
        if j != i and jj == jid and b in opp and turn != "left" and gap < v[j] * YIELD_GAP_S + 8.0:
            return True
    return False


def _posted(town: Town, path: DrivePath, s: float) -> float:
    """Posted speed limit [m/s] of the lane at station s."""
    for lid, a, b in path.lanes:
        if a <= s < b:
            return town.lanes[lid].speed_limit_mps
    return float(path.vlim[-1])


def _lane_end_station(path: DrivePath, lane_id: int) -> float:
    for lid, _a, b in path.lanes:
        if lid == lane_id:
            return b
    return path.length_m


def _ego_track(path: DrivePath, s10, v10, a10, wheelbase_m: float, reasons: tuple) -> EgoTrack:
    """Ego at 10 Hz and 100 Hz from its stations (T,) [m], speeds and accelerations; within a
    step the acceleration is constant. reasons: (reason, reason_kind, reason_ref) tuples (T,)."""
    n = len(s10)
    sub = 10
    tau = np.arange(sub) * (DT_S / sub)
    v_start = v10[:-1, None]
    a = a10[:-1, None]
    # a stop inside a step: the speed stays at zero once reached
    t_stop = np.where(a < 0, v_start / np.maximum(-a, 1e-9), np.inf)
    te = np.minimum(tau[None, :], t_stop)
    s_hi = (s10[:-1, None] + v_start * te + 0.5 * a * te ** 2).ravel()
    v_hi = np.maximum(v_start + a * te, 0.0).ravel()
    a_hi = np.where(tau[None, :] < t_stop, a, 0.0).ravel()
    s_hi = np.append(s_hi, s10[-1])
    v_hi = np.append(v_hi, v10[-1])
    a_hi = np.append(a_hi, a10[-1])
    x, y, h, k = path.at(s_hi)
    steer = np.arctan(wheelbase_m * k)
    t_hi = np.arange(len(s_hi)) * (DT_S / sub)
    hi = dict(t=t_hi, x=x, y=y, yaw=wrap_angle(h), yaw_u=h, v=v_hi, a=a_hi, steer=steer, yaw_rate=v_hi * k, s=s_hi)
    idx = np.arange(n) * sub
    return EgoTrack(t_s=np.arange(n) * DT_S, x=x[idx], y=y[idx], yaw=wrap_angle(h[idx]), v=v_hi[idx], a=a_hi[idx],
                    steer=steer[idx], hi=hi, path=path, s=s10.copy(), reason=reasons[0], reason_kind=reasons[1],
                    wheelbase_m=wheelbase_m, reason_ref=reasons[2])
