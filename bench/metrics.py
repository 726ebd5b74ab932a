"""Closed-loop rollout + rule tests without a model: episodes per second per core, before and after.

World: the golden straight two-lane road, 200-frame episodes (20 s), 100 logged agents
each (platoons in both lanes, parked cars on the shoulder, pedestrians on the verge). The
"model" replays precomputed actions (expert labels with a per-episode speed factor and
some lane drift), so collisions, wrong-way and off-road events occur.

One process runs, on the same worlds and actions, for rules v1 and v2 and for ``log`` and
``reactive`` agents: ``before``, the per-step rule path as it was (``bench/_metrics_anchor.py``:
every ego against every agent box, dense IDM leader search), and ``after``, the current
:class:`~mdnex.metrics.rollout.BatchRollout` (centre-distance broad phase before the
separating-axis test, one map lookup per step, leader search by a sweep along x). Both must give
identical outcomes. ``reference``: the ``before`` path with a shapely overlap predicate
(vectorised ``shapely.intersects`` on box polygons, every pair, every step), v2 ``log``; it must
give identical outcomes too. Each timing is the smallest CPU time (``time.process_time``, one
core) of ``REPEATS`` interleaved runs, so a loaded machine slows both sides alike; ``eps_per_s`` =
episodes / CPU s (episodes end at their termination), ``200step_eps_per_s`` = simulated steps /
CPU s / 200. Rollout construction (padding, rasters) is timed apart. ``--profile`` adds the top
functions of a cProfile of each side (v2, ``log`` and ``reactive``). Targets: >= 300
ep/s ``log``, >= 150 ``reactive`` (moonshot 1,000 ``log``), >= 20x the shapely reference.
"""

from __future__ import annotations

import cProfile
import pstats
import time
from collections import Counter
from pathlib import Path

import numpy as np
import shapely

from bench._metrics_anchor import AnchorRollout
from mdnex.geometry.boxes import box_corners, obb_overlap
from mdnex.geometry.navroute import navigation_route
from mdnex.metrics import golden as G
from mdnex.metrics.config import metric_config
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.metrics.scene import goal_frame_of, scene_from_tables
from mdnex.sim.observation import Actions

N_FRAMES = 200
N_AGENTS = 100
N_EPISODES = 64


def shapely_overlap(ax, ay, ayaw, alen, awid, bx, by, byaw, blen, bwid) -> np.ndarray:
    """Reference overlap predicate: shapely polygons of both boxes, ``shapely.intersects`` (closed)."""
    a = box_corners(ax, ay, ayaw, alen, awid)
    b = box_corners(bx, by, byaw, blen, bwid)
    a, b = np.broadcast_arrays(a, b)
    pa = shapely.polygons(a)
    pb = shapely.polygons(b)
    return shapely.intersects(pa, pb)


def _world(rng: np.random.Generator, k: int, cfg, model):
    t = np.arange(N_FRAMES) * 0.1
    v_ego = 10.0
    log = G.profile_path(np.full(N_FRAMES, v_ego))
    agents = []
    for j in range(30):  # eastbound platoon at the ego's speed, 15-40 m gaps ahead
        x0 = 15.0 + 1.35 + j * rng.uniform(15.0, 40.0)
        agents.append(G.Agent(f"e{j}", np.column_stack([x0 + v_ego * t, np.zeros(N_FRAMES)])))
    for j in range(30):  # westbound traffic
        x0 = rng.uniform(20.0, 400.0)
        v = rng.uniform(6.0, 14.0)
        agents.append(G.Agent(f"w{j}", np.column_stack([x0 - v * t, np.full(N_FRAMES, 3.5)]), np.pi))
    for j in range(20):  # parked on the shoulder
        agents.append(G.Agent(f"p{j}", np.tile([rng.uniform(0.0, 300.0), -2.9], (N_FRAMES, 1))))
    for j in range(N_AGENTS - 80):  # pedestrians on the verge
        x0 = rng.uniform(0.0, 300.0)
        agents.append(G.Agent(f"h{j}", np.column_stack([x0 + 1.2 * t, np.full(N_FRAMES, 7.0)]), 0.0,
                              "pedestrian", 0.6, 0.6))
    tables = G.golden_tables(f"bench-{k:03d}", log, model, agents=agents, speed_limit_mps=13.9,
                             log_id=f"log-{k // 4}")
    # the model: the log's speed times a factor (a few catch up with the car ahead), and every
    # third episode drifts left towards oncoming traffic
    factor = rng.choice([1.0, 1.0, 1.0, 1.05, 1.3])
    path = G.profile_path(np.full(N_FRAMES, v_ego * factor))
    if k % 3 == 0:
        path[:, 1] = G.lane_change(path[:, 0], rng.uniform(10, 80), 25.0, rng.uniform(0.5, 3.5))
    return tables, G.path_actions(path, model)


def _table_policy(scenes, actions):
    """The stand-in model: one gather from a (B, T, 2) action table per step (negligible cost)."""
    table = np.stack([actions[s.episode_id] for s in scenes])
    t_last = table.shape[1] - 1

    def policy(sim, obs) -> Actions:
        a = table[sim.query_rows(), min(sim.t, t_last)]
        return Actions(steer_rad=a[:, 0], speed_norm=a[:, 1])
    return policy


REPEATS = 3


def _make(side: str, scenes, rules, agents: str):
    """A rollout of ``side``: ``after`` (the current code), ``before`` (the anchor) or ``reference``."""
    if side == "after":
        return BatchRollout.from_scenes(scenes, rules, agents=agents)
    return AnchorRollout(scenes, rules, overlap_fn=shapely_overlap if side == "reference" else None, agents=agents)


def _run(side: str, scenes, actions, rules, agents: str = "log", profile: cProfile.Profile | None = None):
    """One timed rollout: (CPU s, outcomes, sim, construction CPU s)."""
    c0 = time.process_time()
    sim = _make(side, scenes, rules, agents)
    build = time.process_time() - c0
    policy = _table_policy(scenes, actions)
    if profile is not None:
        profile.enable()
    c0 = time.process_time()
    outcomes = sim.run(policy)
    cpu = time.process_time() - c0
    if profile is not None:
        profile.disable()
    return cpu, outcomes, sim, build


def _profile_top(prof: cProfile.Profile, n: int = 8) -> list[str]:
    """The n functions with the most own time, as ``'NN.N % file:line(name)'``."""
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values()) or 1.0
    rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:n]
    return [f"{100 * v[2] / total:.1f} % {Path(f).name}:{line}({name})" for (f, line, name), v in rows]


def _key(o):
    """Everything an outcome records, bit for bit (infractions with their values, the trajectory's bytes)."""
    return (o.episode_id, o.termination, o.termination_step, o.success, o.spl, o.goal_reached, o.path_length_m,
            o.optimal_length_m, o.progress_ratio, o.stale_share, o.queries, o.log_inconsistent,
            tuple((i.name, i.step, i.severity, i.agent_id, i.agent_class, repr(i.value), i.detail)
                  for i in o.infractions), o.trajectory.tobytes())


def _matching_ms(built, cfg) -> float:
    """Map matching alone (the navigation route of every episode), ms per episode."""
    t0 = time.process_time()
    for (_meta, frames, _agents, map_df, _signals), _ in built:
        g = goal_frame_of(len(frames), cfg)
        ego = frames[["x_m", "y_m", "yaw_rad"]].to_numpy()
        navigation_route(map_df, ego[: g + 1, :2], ego[: g + 1, 2], cfg.match)
    return 1000 * (time.process_time() - t0) / len(built)


def main(argv: list[str] | None = None) -> dict:
    profile = "--profile" in (argv or [])
    rules = {"v2": load_rules(), "v1": load_rules("v1")}   # v2: the default rules
    cfg = metric_config(rules["v2"])
    rng = np.random.default_rng(0)
    built = [_world(rng, k, cfg, rules["v2"].rollout) for k in range(N_EPISODES)]
    t0 = time.process_time()
    scenes = {"v2": [scene_from_tables(*tables, cfg) for tables, _ in built]}
    build_s = time.process_time() - t0
    scenes["v1"] = [scene_from_tables(*tables, metric_config(rules["v1"])) for tables, _ in built]
    actions = {s.episode_id: a for s, (_, a) in zip(scenes["v2"], built)}

    configs = [(v, a) for v in ("v1", "v2") for a in ("log", "reactive")]
    best: dict = {}
    outs: dict = {}
    construct: dict = {}
    for _ in range(REPEATS):  # interleaved, so that load on the machine hits both sides alike
        for v, a in configs:
            for side in ("before", "after"):
                cpu, out, _sim, build = _run(side, scenes[v], actions, rules[v], a)
                key = (v, a, side)
                best[key] = min(best.get(key, np.inf), cpu)
                outs[key] = out
                construct[key] = min(construct.get(key, np.inf), build)
    ref_cpu, ref_out, sim, _ = _run("reference", scenes["v2"], actions, rules["v2"], "log")

    def steps(out) -> int:
        return int(sum(o.termination_step for o in out))

    table = {}
    for v, a in configs:
        row = {}
        for side in ("before", "after"):
            out, cpu = outs[(v, a, side)], best[(v, a, side)]
            row[f"{side}_eps_per_s"] = round(N_EPISODES / cpu, 1)
            row[f"{side}_200step_eps_per_s"] = round(steps(out) / cpu / N_FRAMES, 1)
        row["speedup"] = round(best[(v, a, "before")] / best[(v, a, "after")], 2)
        row["identical_outcomes"] = [_key(o) for o in outs[(v, a, "before")]] == [_key(o) for o in
                                                                                 outs[(v, a, "after")]]
        row["simulated_steps"] = steps(outs[(v, a, "after")])
        table[f"{v}_{a}"] = row
    identical_ref = [_key(o) for o in ref_out] == [_key(o) for o in outs[("v2", "log", "after")]]

    # overlap checks alone, in the old rollout's call pattern: per step, all episodes x all agents
    traj = sim.trajectory
    ck = sim.checker
    cx = traj[..., 0] + np.cos(traj[..., 2]) * ck.rac[:, None]
    cy = traj[..., 1] + np.sin(traj[..., 2]) * ck.rac[:, None]
    reps = {}
    for name, fn in (("numpy_sat", obb_overlap), ("shapely_vectorised", shapely_overlap)):
        t0 = time.process_time()
        hits = 0
        for t in range(1, N_FRAMES):
            bx = ck.boxes[:, t]
            ok = np.isfinite(cx[:, t])
            ov = fn(np.nan_to_num(cx[:, t, None]), np.nan_to_num(cy[:, t, None]), np.nan_to_num(traj[:, t, 2:3]),
                    ck.length[:, None], ck.width[:, None], bx[..., 0], bx[..., 1], bx[..., 2], bx[..., 3], bx[..., 4])
            hits += int((ov & ck.agent_valid[:, t] & ok[:, None]).sum())
        reps[name] = (time.process_time() - t0, hits)

    result = {
        "rules_version": rules["v2"].version,
        "episodes": N_EPISODES, "frames_per_episode": N_FRAMES, "agents_per_episode": N_AGENTS,
        "timing": f"CPU time of this process (one core), smallest of {REPEATS} interleaved runs; construction apart",
        "rollout": table,
        "reference_shapely_v2_log_eps_per_s": round(N_EPISODES / ref_cpu, 1),
        "reference_shapely_v2_log_200step_eps_per_s": round(steps(ref_out) / ref_cpu / N_FRAMES, 1),
        "after_over_shapely_reference": round(ref_cpu / best[("v2", "log", "after")], 1),
        "before_over_shapely_reference": round(ref_cpu / best[("v2", "log", "before")], 1),
        "identical_outcomes_to_shapely_reference": identical_ref,
        "identical_outcomes": identical_ref and all(r["identical_outcomes"] for r in table.values()),
        "construction_ms_per_episode": {f"{v}_{a}": round(1000 * construct[(v, a, "after")] / N_EPISODES, 1)
                                        for v, a in configs},
        "overlap_only_numpy_sat_eps_per_s": round(N_EPISODES / reps["numpy_sat"][0], 1),
        "overlap_only_shapely_vectorised_eps_per_s": round(N_EPISODES / reps["shapely_vectorised"][0], 1),
        "overlap_hits_equal": reps["numpy_sat"][1] == reps["shapely_vectorised"][1],
        "scene_build_ms_per_episode": round(1000 * build_s / N_EPISODES, 1),
        "map_matching_ms_per_episode": round(_matching_ms(built, cfg), 1),
        "reactive_agents_per_episode": round(float(_make("after", scenes["v2"], rules["v2"], "reactive")
                                                   .reactive.reactive.sum()) / N_EPISODES, 1),
        "terminations_v2_log": dict(Counter(o.termination for o in outs[("v2", "log", "after")])),
        "terminations_v2_reactive": dict(Counter(o.termination for o in outs[("v2", "reactive", "after")])),
        "targets_eps_per_s": {"log": 300, "reactive": 150, "log_moonshot": 1000, "over_shapely_reference": 20},
    }
    if profile:
        prof = {}
        for a in ("log", "reactive"):
            for side in ("before", "after"):
                p = cProfile.Profile()
                _run(side, scenes["v2"], actions, rules["v2"], a, profile=p)
                prof[f"v2_{a}_{side}"] = _profile_top(p)
        result["profile_top_own_time"] = prof
    return result


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(main(sys.argv[1:]), indent=2))
