"""Traffic simulation at 10 Hz: IDM car following, signals, crossing pedestrians, the ego's plan.

Every mover follows a :class:`DrivePath` with a longitudinal IDM controller whose obstacles are
the agents found on its path ahead, red/yellow stop lines and occupied crosswalks. Signals run
protected per-approach phases plus an exclusive pedestrian phase, so no two streams cross on
green. Pedestrians step onto a crosswalk only when every approaching vehicle can still stop
comfortably. The ego follows a smoothed path (continuous curvature), so its rear axle moves
exactly as a kinematic bicycle with front-wheel angle ``atan(wheelbase * kappa)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mdnex import constants as C
from mdnex.constants import DEFAULT_REAR_AXLE_TO_CENTER_M, DEFAULT_VEHICLE_LENGTH_M, DEFAULT_VEHICLE_WIDTH_M, DT_S
from mdnex.geometry.se2 import wrap_angle
from mdnex.synth import geom, scenarios
from mdnex.synth.paths import (LANE_CHANGE_M, DrivePath, LaneChange, PathBank, build_path, plan_ego_route,
                               random_lane_walk)
from mdnex.synth.world import Town

EGO_FRONT_M = DEFAULT_REAR_AXLE_TO_CENTER_M + DEFAULT_VEHICLE_LENGTH_M / 2
EGO_SMOOTH_SIGMA_M = 2.0
LOOKAHEAD_M = 60
YELLOW_STOP_DECEL = 3.0
PED_SAFE_DECEL = 2.5

# kind -> (length, width, height) ranges [m], speed cap [m/s]
KINDS = {
    "car": ((4.2, 4.9), (1.75, 1.95), (1.45, 1.7), None),
    "truck": ((6.5, 8.0), (2.2, 2.5), (2.8, 3.3), 11.0),
    "bus": ((10.5, 12.0), (2.5, 2.6), (3.1, 3.3), 11.0),
    "bicycle": ((1.7, 1.9), (0.55, 0.7), (1.6, 1.8), 5.5),
    "pedestrian": ((0.5, 0.7), (0.5, 0.7), (1.55, 1.9), None),
}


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


def _idm(v, v0, gap, v_lead, a_max, b, t_head, s0):
    v0 = np.maximum(v0, 0.3)
    s_star = s0 + np.maximum(0.0, v * t_head + v * (v - v_lead) / (2 * np.sqrt(a_max * b)))
    return a_max * (1 - (v / v0) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)


def _free_accel(v, v0, a_max):
    return a_max * (1 - (v / np.maximum(v0, 0.3)) ** 4)


class _Ped:
    """A crossing pedestrian shuttling over one crosswalk.

    A staged one (``trigger_m`` set) waits until the ego is within its comfortable stopping
    distance plus ``trigger_m`` of the crossing, crosses once and stays; a ``careless`` one
    (mid-block) does not check whether approaching vehicles can stop.
    """

    def __init__(self, cw, speed, t_ready, at_a, trigger_m=None, careless=False):
        self.cw, self.speed, self.t_ready, self.at_a = cw, speed, t_ready, at_a
        self.trigger_m, self.careless = trigger_m, careless
        self.u = 0.0            # progress 0..1 across
        self.crossing = False
        self.events = None      # cached crossing intervals of the other vehicles' paths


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
    # --- ego plan (re-drawn until it fits the scenario's staging)
    if scenario != C.SCENARIO_NOMINAL:
        config = dataclasses.replace(config, warmup_s=min(config.warmup_s, scenarios.STAGED_WARMUP_S))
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
    ego_xy0 = np.array(ego_path.at(s_ego)[:2])
    # --- movers: the staged ones first, then random traffic off the staged lanes
    movers = []   # dicts: kind, path, s, v, L, W, H, params, script
    placed = [ego_xy0]
    for m in (staging.movers if staging else ()):
        lanes = m["lanes"] if m["changes"] or len(m["lanes"]) > 1 else random_lane_walk(
            town, m["lanes"][0], 14.0 * total_s + 100, rng, first_turn=m.get("first_turn"))
        m = dict(m, path=build_path(town, lanes, m["changes"], vmax_mps=m["vcap"]))
        movers.append(m)
        placed.append(np.array(m["path"].at(m["s"])[:2]))
    keep = staging.keep_lanes if staging else frozenset()
    near = [l for l in road_lanes if np.linalg.norm(l.xy.mean(0) - ego_xy0) < config.radius_m and l.id not in keep]
    want = [("car", 0.8), ("truck", 0.12), ("bus", 0.08)]
    kinds = [k for k, _ in want]
    probs = np.array([p for _, p in want])
    for n, bike in ((config.n_cyclists, True), (config.n_vehicles, False)):  # bikes first: kerb lanes fill up
        tries = 0
        count = 0
        while count < n and tries < n * 30:
            tries += 1
            lane = near[int(rng.integers(len(near)))]
            if bike:
                lane_ok = lane.index == 0
                if not lane_ok:
                    continue
            s0 = float(rng.uniform(8.0, lane.length_m - 12.0))
            p = geom.interp_xy(s0, lane.s, lane.xy)
            pa = np.asarray(placed)
            if np.hypot(pa[:, 0] - p[0], pa[:, 1] - p[1]).min() < (18.0 if bike else 16.0):
                continue
            kind = "bicycle" if bike else kinds[int(rng.choice(len(kinds), p=probs))]
            (l0, l1), (w0, w1), (h0, h1), vcap = KINDS[kind]
            seq = random_lane_walk(town, lane.id, 14.0 * total_s + 100, rng)
            path = build_path(town, seq, vmax_mps=vcap)
            movers.append(dict(kind=kind, path=path, s=s0, v=float(min(path.vlim[int(s0 / 0.5)], 8.0)),
                               L=float(rng.uniform(l0, l1)), W=float(rng.uniform(w0, w1)),
                               H=float(rng.uniform(h0, h1)), a_max=float(rng.uniform(1.2, 2.0)),
                               b=2.5, T=float(rng.uniform(1.0, 1.6)), s0=2.0, fac=float(rng.uniform(0.9, 1.05)),
                               script=None))
            placed.append(p)
            count += 1
    # --- static parked cars
    spots = town.parking_spots
    d_sp = np.linalg.norm(spots[:, :2] - ego_xy0, axis=1) if len(spots) else np.zeros(0)
    sel = np.nonzero((d_sp < config.radius_m) & (rng.random(len(spots)) < config.parked_fraction))[0]
    parked = []
    for i in sel:
        (l0, l1), (w0, w1), (h0, h1), _ = KINDS["car"]
        parked.append(dict(x=spots[i, 0], y=spots[i, 1], yaw=spots[i, 2], L=float(rng.uniform(l0, l1)),
                           W=float(rng.uniform(w0, w1)), H=float(rng.uniform(h0, h1))))
    # --- pedestrians
    walk_paths = [p for p in town.sidewalk_paths if np.linalg.norm(p.mean(0) - ego_xy0) < config.radius_m]
    walkers = []
    for _ in range(config.n_walkers if walk_paths else 0):
        p = walk_paths[int(rng.integers(len(walk_paths)))]
        walkers.append(dict(path=p, s=geom.arc_length(p), u0=float(rng.random()), speed=float(rng.uniform(1.1, 1.6)),
                            size=[float(rng.uniform(*KINDS["pedestrian"][k])) for k in range(3)]))
    staged_cw = {c.id for c, *_ in (staging.crossers if staging else ())}
    near_cw = [c for c in town.crosswalks if np.linalg.norm(c.polygon.mean(0) - ego_xy0) < config.radius_m * 0.8
               and c.id not in staged_cw]
    rng.shuffle(near_cw)
    crossers = [_Ped(c, speed, np.inf, at_a, trigger_m=trig, careless=careless)
                for c, speed, at_a, trig, careless in (staging.crossers if staging else ())]
    crossers += [_Ped(c, float(rng.uniform(1.2, 1.5)), float(rng.uniform(0, 12)), bool(rng.random() < 0.5))
                 for c in near_cw[:config.n_crossers]]
    cross_size = [[float(rng.uniform(*KINDS["pedestrian"][k])) for k in range(3)] for _ in crossers]
    return _run(town, config, seed, wheelbase_m, ego_lanes, changes, ego_path, s_ego, v_ego,
                movers, parked, walkers, crossers, cross_size, ego_size, staging)


def _run(town, config, seed, wheelbase_m, ego_lanes, changes, ego_path, s_ego, v_ego,
         movers, parked, walkers, crossers, cross_size, ego_size, staging=None) -> SceneSim:
    ego_len, ego_wid, ego_rc = ego_size
    clock = staging.signal_clock_s if staging else 0.0
    scripts = [(1 + k, m["script"], m) for k, m in enumerate(movers) if m.get("script") is not None]
    n_scene = int(round(config.duration_s / DT_S)) + 1
    warm = int(round(config.warmup_s / DT_S))
    n_steps = warm + n_scene + int(round(config.slack_s / DT_S))
    n_mov = len(movers)
    n_ped = len(walkers) + len(crossers)
    n_all = 1 + n_mov + len(parked) + n_ped
    L = np.array([ego_len] + [m["L"] for m in movers] + [p["L"] for p in parked]
                 + [w["size"][0] for w in walkers] + [c[0] for c in cross_size])
    W = np.array([ego_wid] + [m["W"] for m in movers] + [p["W"] for p in parked]
                 + [w["size"][1] for w in walkers] + [c[1] for c in cross_size])
    s = np.array([s_ego] + [m["s"] for m in movers])
    v = np.array([v_ego] + [m["v"] for m in movers])
    a_max = np.array([1.6] + [m["a_max"] for m in movers])
    bb = np.array([2.2] + [m["b"] for m in movers])
    th = np.array([1.5] + [m["T"] for m in movers])
    s0 = np.array([3.0] + [m["s0"] for m in movers])
    fac = np.array([1.0] + [m["fac"] for m in movers])
    front = np.array([ego_rc + ego_len / 2] + [m["L"] / 2 for m in movers])
    paths = [ego_path] + [m["path"] for m in movers]
    active = np.ones(1 + n_mov, bool)
    px, py, pyaw = np.zeros(n_all), np.zeros(n_all), np.zeros(n_all)
    pv = np.zeros(n_all)
    for k, p in enumerate(parked):
        i = 1 + n_mov + k
        px[i], py[i], pyaw[i] = p["x"], p["y"], p["yaw"]
    hist = np.zeros((n_steps, n_all, 4))
    valid_hist = np.ones((n_steps, n_all), bool)
    s_hist = np.zeros(n_steps)
    a_hist = np.zeros(n_steps)
    reason, reason_kind, reason_ref = [], [], []
    n_j = len(town.junctions)
    max_app = max((len(j.approaches) for j in town.junctions), default=1)
    sig_hist = -np.ones((n_steps, n_j, max_app), np.int8)
    cw_hist = np.zeros((n_steps, len(town.crosswalks)), bool)
    committed: set = set()
    arrive: dict = {}      # (vehicle, stop station) -> (arrival time, junction) at an all-way stop
    granted: dict = {}     # (vehicle, stop station) -> (junction, station where it has cleared the box)
    passed: set = set()
    kinds_all = ["ego"] + [m["kind"] for m in movers] + ["car"] * len(parked) + ["pedestrian"] * n_ped
    look = np.arange(0, LOOKAHEAD_M + 1, 2.0)
    t_all = (np.arange(n_steps) - warm) * DT_S
    for j in town.junctions:
        if j.control == "signal":
            na = len(j.approaches)
            sig_hist[:, j.id, :na] = j.signal.state(np.arange(na)[None, :], t_all[:, None] + clock)
    # sidewalk walkers shuttle along their path independently of everyone: precompute them
    walk_pos = []
    for w in walkers:
        total = w["s"][-1]
        d = (w["u0"] * 2 * total + w["speed"] * (np.arange(n_steps) * DT_S)) % (2 * total)
        fwd = d < total
        dd = np.where(fwd, d, 2 * total - d)
        hh = np.interp(dd, w["s"], np.unwrap(geom.headings(w["path"])))
        walk_pos.append((np.interp(dd, w["s"], w["path"][:, 0]), np.interp(dd, w["s"], w["path"][:, 1]),
                         np.where(fwd, hh, hh + np.pi)))
    bank = PathBank(paths)
    # agents a vehicle can meet on its path: movers and crossing pedestrians (parked cars and
    # sidewalk walkers stay off the lanes)
    det = np.concatenate([np.arange(1 + n_mov), np.arange(n_all - len(crossers), n_all)]).astype(int)
    ext = np.clip(L[det] / 2 - W[det] / 2, 0.0, None)
    for step in range(n_steps):
        t = (step - warm) * DT_S
        # --- poses
        x, y, h = bank.gather(s[:, None])
        h = h[:, 0]
        px[:1 + n_mov] = x[:, 0]
        py[:1 + n_mov] = y[:, 0]
        # ego (x, y) is the rear axle; its box centre is ahead of it
        px[0] += np.cos(h[0]) * ego_rc
        py[0] += np.sin(h[0]) * ego_rc
        pyaw[:1 + n_mov], pv[:1 + n_mov] = h, v
        for k, w in enumerate(walkers):
            i = 1 + n_mov + len(parked) + k
            wx, wy, wh = walk_pos[k]
            px[i], py[i], pyaw[i], pv[i] = wx[step], wy[step], wh[step], w["speed"]
        _update_crossers(town, crossers, t, paths, s, v, front, active, n_mov, staging)
        for k, c in enumerate(crossers):
            i = 1 + n_mov + len(parked) + len(walkers) + k
            # progress u runs from the side the pedestrian started on
            a_end, b_end = (c.cw.a, c.cw.b) if c.at_a else (c.cw.b, c.cw.a)
            xy = a_end + (b_end - a_end) * c.u
            px[i], py[i] = xy
            pyaw[i] = np.arctan2(*(b_end - a_end)[::-1])
            pv[i] = c.speed if c.crossing else 0.0
        occupied = {c.cw.id for c in crossers if c.crossing}
        for c in occupied:
            if c < len(town.crosswalks):
                cw_hist[step, c] = True
        for i, sc, m in scripts:
            if sc.kind == "cut_in" and active[i]:
                _cut_in(town, sc, m, i, t, s, v, L, front, paths, bank)
        # all-way stops: a junction is busy while a vehicle it let go has not cleared its connector
        busy = set()
        for key, (jid_, release) in list(granted.items()):
            if active[key[0]] and s[key[0]] - L[key[0]] < release:
                busy.add(jid_)
            else:
                del granted[key]
        hist[step, :, 0], hist[step, :, 1], hist[step, :, 2], hist[step, :, 3] = px, py, pyaw, pv
        valid_hist[step, :1 + n_mov] = active
        s_hist[step] = s[0]
        # --- controls: agents on the path ahead (vectorised over vehicles x points x agents)
        ax_, ay_, ah_ = bank.gather(s[:, None] + look[None, :])
        cxy = np.cos(pyaw[det]) * ext, np.sin(pyaw[det]) * ext
        qx = np.concatenate([px[det], px[det] - cxy[0], px[det] + cxy[0]]).astype(np.float32)
        qy = np.concatenate([py[det], py[det] - cxy[1], py[det] + cxy[1]]).astype(np.float32)
        ax32, ay32 = ax_.astype(np.float32), ay_.astype(np.float32)
        d2 = (ax32[:, :, None] - qx[None, None, :]) ** 2 + (ay32[:, :, None] - qy[None, None, :]) ** 2
        thr = W[:1 + n_mov, None] / 2 + W[det][None, :] / 2 + 0.45
        thr2 = np.tile(thr * thr, (1, 3)).astype(np.float32)
        hit = (d2 < thr2[:, None, :]).reshape(len(s), len(look), 3, len(det)).any(2)
        hit[np.arange(1 + n_mov), :, np.arange(1 + n_mov)] = False
        alive = np.concatenate([active, np.ones(len(crossers), bool)])
        hit &= alive[None, None, :]
        hit[~active] = False
        any_hit = hit.any(1)
        kfirst = np.argmax(hit, axis=1)
        gap = look[kfirst] - front[:, None]
        hdg = np.take_along_axis(ah_, kfirst, axis=1)
        lead_v = np.maximum(0.0, pv[det][None, :] * np.cos(pyaw[det][None, :] - hdg))
        use = any_hit & (gap >= -1.0)
        vlim_now = bank.vlim_at(s)
        v0 = fac * vlim_now
        a_lead = _idm(v[:, None], v0[:, None], gap, lead_v, a_max[:, None], bb[:, None], th[:, None], s0[:, None])
        a_lead = np.where(use, a_lead, np.inf)
        j_lead = np.argmin(a_lead, axis=1)
        acc = np.minimum(_free_accel(v, v0, a_max), a_lead[np.arange(1 + n_mov), j_lead])
        why = ["lead" if a_lead[0, j_lead[0]] <= _free_accel(v[0], v0[0], a_max[0]) else "free"]
        why_kind = kinds_all[det[j_lead[0]]] if why[0] == "lead" else ""
        why_ref = int(det[j_lead[0]]) if why[0] == "lead" else -1
        nxt = _next_stops(town, paths, s, front, active)
        if why[0] == "free" and vlim_now[0] < _posted(town, paths[0], s[0]) - 0.5:
            why[0] = "curve"
        for i in range(1 + n_mov):
            if not active[i]:
                continue
            path = paths[i]
            cand = []
            for s_stop, jid, app in path.stops:
                g = s_stop - (s[i] + front[i])
                if g < -0.5:
                    continue
                if g > LOOKAHEAD_M:
                    break
                if town.junctions[jid].control == "stop":
                    key = (i, round(s_stop, 2))
                    if key in passed:
                        break
                    if g < 2.0 and v[i] < 0.3:
                        arrive.setdefault(key, (t, jid))
                    mine = arrive.get(key)
                    if mine is not None and t - mine[0] >= 1.0 and jid not in busy:
                        first = min((a_t, k_) for k_, (a_t, j_) in arrive.items() if j_ == jid and active[k_[0]])
                        if first[1] == key:
                            release = next((b_ for _, a_, b_ in path.lanes if a_ >= s_stop - 0.5),
                                           s_stop + 30.0)
                            granted[key] = (jid, release)
                            passed.add(key)
                            busy.add(jid)
                            del arrive[key]
                            break
                    cand.append((_idm(v[i], v0[i], g + s0[i] - 0.5, 0.0, a_max[i], bb[i], th[i], s0[i]),
                                 "stop_sign", jid))
                    break
                col = int(sig_hist[step, jid, app])
                if col == 0 or (col == 1 and g > v[i] ** 2 / (2 * YELLOW_STOP_DECEL)):
                    cand.append((_idm(v[i], v0[i], g + s0[i] - 0.5, 0.0, a_max[i], bb[i], th[i], s0[i]),
                                 "red" if col == 0 else "yellow", jid))
                elif _must_yield(town, i, jid, app, nxt, v):
                    cand.append((_idm(v[i], v0[i], g + s0[i] - 0.5, 0.0, a_max[i], bb[i], th[i], s0[i]),
                                 "yield", jid))
                break
            cws = path.crosswalks
            if i == 0 and staging is not None and staging.midblock is not None:
                cws = cws + (staging.midblock,)
            for c0, c1, cw in cws:
                g = c0 - 1.0 - (s[i] + front[i])
                if g > LOOKAHEAD_M:
                    continue
                if cw in occupied and g > -0.8:
                    cand.append((_idm(v[i], v0[i], g + s0[i] - 0.5, 0.0, a_max[i], bb[i], th[i], s0[i]),
                                 "crosswalk", cw))
            if i == 0:
                for idx, lc in list(changes.items()):
                    if idx in committed:
                        continue
                    if s[0] < lc.s_start - 12.0:
                        break
                    if _lane_gap_free(town, lc, s[0], ego_path, px, py, n_mov, active):
                        committed.add(idx)
                        break
                    if lc.s_start + 5.0 + LANE_CHANGE_M <= _lane_end_station(ego_path, lc.src) - 30.0:
                        changes[idx] = LaneChange(lc.src, lc.dst, lc.s_start + 5.0)
                        ego_path = build_path(town, ego_lanes, changes, smooth_sigma_m=EGO_SMOOTH_SIGMA_M,
                                              step_m=0.25)
                        paths[0] = ego_path
                        bank.replace(0, ego_path)
                    else:
                        g = lc.s_start - 9.0 - s[0]
                        cand.append((_idm(v[0], v0[0], g + s0[0], 0.0, a_max[0], bb[0], th[0], s0[0]),
                                     "lane_change_wait", -1))
                    break
            for a_c, w_c, ref in cand:
                if a_c < acc[i]:
                    acc[i] = a_c
                    if i == 0:
                        why[0], why_kind, why_ref = w_c, "", ref
        for i, sc, _ in scripts:
            if active[i]:
                acc[i] = sc.accel(t, float(v[i]), float(acc[i]), DT_S)
        reason.append(why[0])
        reason_kind.append(why_kind)
        reason_ref.append(why_ref)
        lo = np.full(1 + n_mov, -8.0)
        lo[0] = -7.5
        hi = np.full(1 + n_mov, 4.0)
        hi[0] = 3.5
        acc = np.where(active, np.clip(acc, lo, hi), 0.0)
        v_new = v + acc * DT_S
        stop = v_new < 0
        ds = np.where(stop, v ** 2 / np.maximum(-2 * acc, 1e-9), (v + np.maximum(v_new, 0)) / 2 * DT_S)
        acc = np.where(stop, -v / DT_S, acc)
        a_hist[step] = acc[0]
        s = s + ds
        v = np.maximum(v_new, 0.0)
        for i in range(1, 1 + n_mov):
            if s[i] > paths[i].length_m - 1.0:
                active[i] = False
    starts = np.arange(warm, n_steps - n_scene + 1, int(round(1.0 / DT_S)))
    cause = _interaction_steps(staging, reason, reason_ref, scripts, n_mov, len(parked) + len(walkers))
    if staging is not None and staging.scenario == "lead_brake":  # following only counts once it brakes
        cause &= t_all >= min(sc.t0_s for _, sc, _ in scripts)
    if cause.any():
        # the interaction two fifths into the window, so most evaluation windows of the scene hold it
        centre = float(np.mean(np.nonzero(cause)[0]))
        k0 = int(starts[int(np.argmin(np.abs(starts + 0.4 * n_scene - centre)))])
    else:
        travel = s_hist[starts + n_scene - 1] - s_hist[starts]
        ok = np.nonzero(travel >= config.min_travel_m)[0]
        k0 = int(starts[ok[0]] if len(ok) else starts[int(np.argmax(travel))])
    sl = slice(k0, k0 + n_scene)
    ego = _ego_track(ego_path, s_hist[sl], hist[sl, 0, 3], a_hist[sl], wheelbase_m, k0,
                     tuple(reason[sl]), tuple(reason_kind[sl]), tuple(reason_ref[sl]))
    window_cause = cause[sl]
    scenario = staging.scenario if staging is not None and window_cause.any() else C.SCENARIO_NOMINAL
    tracks = []
    for i in range(1, n_all):
        tracks.append(Track(id=i, kind=kinds_all[i], length_m=float(L[i]), width_m=float(W[i]),
                            height_m=float(_height(i, movers, parked, walkers, cross_size, n_mov)),
                            x=hist[sl, i, 0].copy(), y=hist[sl, i, 1].copy(), yaw=wrap_angle(hist[sl, i, 2]),
                            speed=hist[sl, i, 3].copy(), valid=valid_hist[sl, i].copy(),
                            parked=(1 + n_mov) <= i < (1 + n_mov + len(parked))))
    return SceneSim(town=town, config=config, seed=seed, tracks=tuple(tracks), ego=ego,
                    signal_state=sig_hist[sl].copy(), ped_crossing=cw_hist[sl].copy(),
                    signal_clock_s=clock + (k0 - warm) * DT_S,
                    scenario=scenario, interaction=window_cause if scenario != C.SCENARIO_NOMINAL
                    else np.zeros(n_scene, bool))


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


def _cut_in(town: Town, sc, m: dict, i: int, t: float, s, v, L, front, paths, bank) -> None:
    """A staged cut-in: pace the ego, then change into its lane once the rear gap is 3..12 m."""
    gap = s[i] - L[i] / 2 - (s[0] + front[0])
    if sc.state == "wait":
        v_target = max(0.0, v[0] + 1.0 * (sc.lead_m - gap))
        sc.pace_mps2 = float(np.clip(2.0 * (v_target - v[i]), -3.0, 3.0))
        lane_end = paths[i].lanes[0][2]
        late = s[i] + sc.change_m + 12.0 >= lane_end
        if (t >= sc.t0_s or late) and 2.0 <= gap <= 14.0 and s[i] + sc.change_m + 5.0 < lane_end:
            lc = LaneChange(m["cut_in_lanes"][0], sc.dst_lane, float(s[i]) + 0.5, sc.change_m)
            paths[i] = build_path(town, m["cut_in_lanes"], {0: lc}, vmax_mps=m["vcap"])
            bank.replace(i, paths[i])
            sc.state, sc.until_s = "changing", float(s[i]) + 0.5 + sc.change_m
    elif sc.state == "changing" and s[i] >= sc.until_s:
        sc.state, sc.until_s = "braking", t + sc.hold_s


def _interaction_steps(staging, reason, reason_ref, scripts, n_mov: int, n_static_peds: int) -> np.ndarray:
    """(n_steps,) bool: the ego's speed was limited by the staged interaction."""
    n = len(reason)
    if staging is None:
        return np.zeros(n, bool)
    kinds = scenarios.CAUSES[staging.scenario]
    staged = {i for i, _, _ in scripts} if staging.scenario in ("lead_brake", "cut_in", "stopped_vehicle") else set()
    if staging.scenario.startswith("ped_"):
        # staged crossers come first among the crossing pedestrians (agent index after parked + walkers)
        staged = set(range(1 + n_mov + n_static_peds, 1 + n_mov + n_static_peds + len(staging.crossers)))
    out = np.zeros(n, bool)
    for k in range(n):
        r, ref = reason[k], reason_ref[k]
        if r not in kinds:
            continue
        if r == "lead":
            out[k] = ref in staged
        elif staging.ref is not None:
            out[k] = ref == staging.ref
        else:
            out[k] = True
    return out


def _posted(town: Town, path: DrivePath, s: float) -> float:
    """Posted speed limit [m/s] of the lane at station s."""
    for lid, a, b in path.lanes:
        if a <= s < b:
            return town.lanes[lid].speed_limit_mps
    return float(path.vlim[-1])


def _height(i, movers, parked, walkers, cross_size, n_mov):
    if i <= n_mov:
        return movers[i - 1]["H"]
    i -= 1 + n_mov
    if i < len(parked):
        return parked[i]["H"]
    i -= len(parked)
    if i < len(walkers):
        return walkers[i]["size"][2]
    return cross_size[i - len(walkers)][2]


def _lane_end_station(path: DrivePath, lane_id: int) -> float:
    for lid, a, b in path.lanes:
        if lid == lane_id:
            return b
    return path.length_m


def _lane_gap_free(town, lc: LaneChange, s_ego, path, px, py, n_mov, active) -> bool:
    """No other vehicle within 2.2 m of the target lane from 20 m behind the ego to 15 m past the change."""
    dst = town.lanes[lc.dst]
    seg0 = next((a for lid, a, b in path.lanes if lid == lc.src), 0.0)
    i0 = max(0, int((s_ego - seg0 - 22.0) / 0.5))
    i1 = min(len(dst.xy), int((lc.s_start - seg0 + lc.length_m + 15.0) / 0.5))
    if i1 <= i0:
        return True
    pts = dst.xy[i0:i1]
    idx = np.nonzero(active[1:])[0] + 1
    if not len(idx):
        return True
    d = np.hypot(pts[:, None, 0] - px[None, idx], pts[:, None, 1] - py[None, idx])
    return bool(d.min() > 2.6)


def _update_crossers(town, crossers, t, paths, s, v, front, active, n_mov, staging=None) -> None:
    clock = staging.signal_clock_s if staging is not None else 0.0
    for c in crossers:
        if c.crossing:
            width = np.linalg.norm(c.cw.b - c.cw.a)
            c.u += c.speed * DT_S / width
            if c.u >= 1.0:
                c.u, c.crossing, c.at_a = 0.0, False, not c.at_a
                # rest on the far side before crossing back (a staged pedestrian stays there)
                if c.trigger_m is not None:
                    c.t_ready, c.trigger_m = np.inf, None
                else:
                    c.t_ready = t + 15.0 + (c.cw.id * 7919 + int(round(t * 10))) % 200 / 10.0
            continue
        if c.trigger_m is not None and staging is not None:
            # by distance only: the crossing was chosen where the ego arrives after the gate
            if not _ego_within_trigger(c, paths, s, v, front, staging):
                continue
            c.t_ready = t
            if c.careless:
                c.crossing = True
                continue
        if t < c.t_ready:
            continue
        jn = town.junctions[c.cw.junction] if c.cw.junction >= 0 else None
        if jn is not None and jn.control == "signal" and jn.signal.ped_s > 0 \
                and jn.signal.ped_time_left(t + clock) < 3.0:
            continue
        # every (vehicle, crossing interval) on this crosswalk; the ego's path may be rebuilt, so it is looked up live
        idx, c0, c1 = _cw_events(c, paths)
        keep = active[idx] & ((idx == 0) if c.trigger_m is not None else True)  # a staged one watches the ego
        idx, c0, c1 = idx[keep], c0[keep], c1[keep]
        gap = c0 - (s[idx] + front[idx])
        # on the crossing, or too close to stop comfortably (a waiting car also holds pedestrians back)
        threat = (-(c1 - c0) - 2 * front[idx] - 1.0 < gap) & (gap < v[idx] ** 2 / (2 * PED_SAFE_DECEL) + 6.0)
        if not threat.any():
            c.crossing = True


def _ego_within_trigger(c, paths, s, v, front, staging) -> bool:
    """The ego is ahead of the staged crossing by less than its comfortable stopping distance + trigger_m."""
    if staging.midblock is not None and c.cw.id == staging.midblock[2]:
        starts = [staging.midblock[0]]
    else:
        starts = [a for a, _, cw in paths[0].crosswalks if cw == c.cw.id]
    head = s[0] + front[0]
    return any(0.0 < c0 - head <= v[0] ** 2 / (2 * PED_SAFE_DECEL) + 6.0 + c.trigger_m for c0 in starts)


def _cw_events(c, paths):
    """(vehicle index, c0, c1) arrays of the crosswalk's intervals on all paths; cached except for the ego."""
    if c.events is None:
        rows = [(i, a, b) for i, p in enumerate(paths) if i > 0 for a, b, cw in p.crosswalks if cw == c.cw.id]
        c.events = rows
    rows = c.events + [(0, a, b) for a, b, cw in paths[0].crosswalks if cw == c.cw.id]
    if not rows:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    arr = np.array(rows, float)
    return arr[:, 0].astype(int), arr[:, 1], arr[:, 2]


def _ego_track(path: DrivePath, s10, v10, a10, wheelbase_m, warm, reason, reason_kind, reason_ref=()) -> EgoTrack:
    """Ego at 10 Hz and 100 Hz from its stations; within a step the acceleration is constant."""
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
                    steer=steer[idx], hi=hi, path=path, s=s10.copy(), reason=reason, reason_kind=reason_kind,
                    wheelbase_m=wheelbase_m, reason_ref=reason_ref)
