"""Closed-loop rollout + rule tests without a model: episodes per second per core.

World: the golden straight two-lane road, 200-frame episodes (20 s), 100 logged agents
each (platoons in both lanes, parked cars on the shoulder, pedestrians on the verge). The
"model" replays precomputed actions (expert labels with a per-episode speed factor and
some lane drift), so collisions, wrong-way and off-road events occur. The same rollout
runs twice in one process: with the float32 separating-axis test (numpy) and with a
shapely reference (vectorised ``shapely.intersects`` on box polygons per step); both
must give identical outcomes. Reported anchors (overlap checks alone, ~100 agents x 200
steps, median of 9 runs on a reference machine): shapely loop 1.24 ep/s, shapely
vectorised 19.5 ep/s, numpy SAT 662 ep/s; target >= 300 ep/s for the whole rollout + rules
and >= 20x the shapely reference. The same worlds also run under rules v1 in the same
process, as the side-by-side anchor of the v2 rollout, and with reactive (IDM) agents.
"""

from __future__ import annotations

import time

import numpy as np
import shapely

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


def _run(scenes, actions, rules, overlap_fn, agents="log"):
    sim = BatchRollout.from_scenes(scenes, rules, overlap_fn=overlap_fn, agents=agents)
    policy = _table_policy(scenes, actions)
    t0, c0 = time.perf_counter(), time.process_time()
    outcomes = sim.run(policy)
    return (time.perf_counter() - t0, time.process_time() - c0), outcomes, sim


def _key(o):
    return (o.episode_id, o.termination, o.termination_step, o.success, round(o.spl, 9),
            tuple((i.name, i.step, i.severity, i.agent_id, i.detail) for i in o.infractions))


def _matching_ms(built, cfg) -> float:
    """Map matching alone (the navigation route of every episode), ms per episode."""
    t0 = time.process_time()
    for (_meta, frames, _agents, map_df, _signals), _ in built:
        g = goal_frame_of(len(frames), cfg)
        ego = frames[["x_m", "y_m", "yaw_rad"]].to_numpy()
        navigation_route(map_df, ego[: g + 1, :2], ego[: g + 1, 2], cfg.match)
    return 1000 * (time.process_time() - t0) / len(built)


def main() -> dict:
    rules = load_rules()                     # the default rules (v2)
    cfg = metric_config(rules)
    rng = np.random.default_rng(0)
    built = [_world(rng, k, cfg, rules.rollout) for k in range(N_EPISODES)]
    t0 = time.process_time()
    scenes = [scene_from_tables(*tables, cfg) for tables, _ in built]
    build_s = time.process_time() - t0
    actions = {s.episode_id: a for s, (_, a) in zip(scenes, built)}

    (np_s, np_cpu), np_out, sim = _run(scenes, actions, rules, None)
    (sh_s, sh_cpu), sh_out, _ = _run(scenes, actions, rules, shapely_overlap)
    identical = [_key(a) for a in np_out] == [_key(b) for b in sh_out]
    # anchor in the same run: the same worlds under rules v1 (logged-path route, v1 goal test)
    v1 = load_rules("v1")
    v1_scenes = [scene_from_tables(*tables, metric_config(v1)) for tables, _ in built]
    (_, v1_cpu), v1_out, _ = _run(v1_scenes, actions, v1, None)
    v1_steps = int(sum(o.termination_step for o in v1_out))
    # reactive agents (IDM along the logged paths), same worlds and actions
    (_, re_cpu), re_out, re_sim = _run(scenes, actions, rules, None, agents="reactive")
    re_steps = int(sum(o.termination_step for o in re_out))
    steps = int(sum(o.termination_step for o in np_out))

    # overlap checks alone, in the rollout's call pattern: per step, all episodes x all agents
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
    loop_s = None
    if True:  # per-pair shapely loop on a few episodes (the slowest anchor)
        t0 = time.process_time()
        few = 2
        longest = np.argsort(-np.isfinite(cx).sum(axis=1))[:few]
        for b in longest:
            for t in range(1, N_FRAMES):
                if not np.isfinite(cx[b, t]):
                    break
                ego = shapely.Polygon(box_corners(cx[b, t], cy[b, t], traj[b, t, 2], ck.length[b], ck.width[b]))
                for a in range(N_AGENTS):
                    box = ck.boxes[b, t, a]
                    ego.intersects(shapely.Polygon(box_corners(*box)))
        loop_s = (time.process_time() - t0) / few * (N_FRAMES - 1) / max(np.isfinite(cx[longest]).sum() / few - 1, 1)

    terms = {}
    for o in np_out:
        terms[o.termination] = terms.get(o.termination, 0) + 1
    return {
        "rules_version": rules.version,
        "episodes": N_EPISODES, "frames_per_episode": N_FRAMES, "agents_per_episode": N_AGENTS,
        "simulated_steps": steps,
        "rollout_numpy_eps_per_s": round(N_EPISODES / np_cpu, 1),
        "rollout_numpy_200step_eps_per_s": round(steps / np_cpu / N_FRAMES, 1),
        "rollout_shapely_eps_per_s": round(N_EPISODES / sh_cpu, 1),
        "rollout_shapely_200step_eps_per_s": round(steps / sh_cpu / N_FRAMES, 1),
        "rollout_speedup_vs_shapely": round(sh_cpu / np_cpu, 2),
        "rollout_numpy_wall_eps_per_s": round(N_EPISODES / np_s, 1),
        "rollout_shapely_wall_eps_per_s": round(N_EPISODES / sh_s, 1),
        "timing": "CPU time of this process (per core); *_wall_* = wall clock",
        "identical_outcomes": identical,
        "overlap_only_numpy_sat_eps_per_s": round(N_EPISODES / reps["numpy_sat"][0], 1),
        "overlap_only_shapely_vectorised_eps_per_s": round(N_EPISODES / reps["shapely_vectorised"][0], 1),
        "overlap_only_shapely_loop_eps_per_s": round(1.0 / loop_s, 2),
        "overlap_hits_equal": reps["numpy_sat"][1] == reps["shapely_vectorised"][1],
        "scene_build_ms_per_episode": round(1000 * build_s / N_EPISODES, 1),
        "map_matching_ms_per_episode": round(_matching_ms(built, cfg), 1),
        "v1_rollout_numpy_200step_eps_per_s": round(v1_steps / v1_cpu / N_FRAMES, 1),
        "v2_over_v1_speed": round((steps / np_cpu) / (v1_steps / v1_cpu), 2),
        "reactive_rollout_numpy_200step_eps_per_s": round(re_steps / re_cpu / N_FRAMES, 1),
        "reactive_over_log_speed": round((re_steps / re_cpu) / (steps / np_cpu), 2),
        "reactive_agents_per_episode": round(float(re_sim.reactive.reactive.sum()) / N_EPISODES, 1),
        "terminations": terms,
        "reported_anchors_eps_per_s": {"shapely_loop": 1.24, "shapely_vectorised": 19.5, "numpy_sat": 662,
                                       "target_rollout": 300},
    }


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=2))
