"""Evaluation throughput of pure-pursuit (episodes/s) and the harness's per-step overhead.

Dataset: ``python -m bench evaluate DS`` (or ``MDNEX_BENCH_DATASET``); without one the
default embedded set is built once into a cache folder (``mdnex synth`` + ``mdnex convert
nuscenes`` with the rules' evaluation windows). The test split is used when it exists,
else every episode (reported as ``split``).

Figures, all in one run on the same episodes:
* closed-loop episodes/s: local 1 worker (plugin sandboxed, and in-process: the sandbox's cost),
  local 2 workers, Ray 2 workers (Ray start-up included, and with a pre-started Ray) - each
  from an empty results folder;
* per-step harness overhead excluding the model: one work item of 16 episodes stepped
  with timers around observation building, the fault guard, and the simulator step
  (rollout + rule tests); the model's own ``act`` time is reported separately.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

CACHE = Path(tempfile.gettempdir()) / "mdnex-bench-evaluate"


def _build_default() -> Path:
    ds = CACHE / "ds"
    if (ds / "mdnex.json").exists():
        return ds
    from mdnex.metrics.rules import load_rules

    ep = load_rules().episode
    raw = CACHE / "raw"
    shutil.rmtree(CACHE, ignore_errors=True)
    CACHE.mkdir(parents=True)
    exe = ["mdnex"]
    subprocess.run(exe + ["synth", "--out", str(raw), "--formats", "nuscenes"], check=True)
    subprocess.run(exe + ["convert", "nuscenes", "--dataroot", str(raw / "nuscenes"), "--version", "v1.0-synth",
                          "--out", str(ds), "--window-s", str(ep.window_s),
                          "--stride-s", str(ep.stride_s), "-q"], check=True)
    return ds


def _throughput(ds: Path, split, n: int, workers: int, executor: str, root: Path, sandbox: bool = True) -> dict:
    from mdnex.eval import EvalConfig, evaluate

    out = root / f"{executor}-{workers}-{time.monotonic_ns()}"
    t0 = time.perf_counter()
    s = evaluate(ds, "pure-pursuit", out, EvalConfig(split=split, workers=workers, executor=executor, quiet=True,
                                                    batch_size=max(1, -(-n // (2 * workers))) if workers > 1 else 16,
                                                    sandbox=sandbox))
    wall = time.perf_counter() - t0
    return {"episodes": s["episodes"], "wall_s": round(wall, 3), "episodes_per_s": round(s["episodes"] / wall, 2),
            "sr": s["sr"]}


def _overhead(ds: Path, ids: list[str]) -> dict:
    """Timers around each harness stage for one 16-episode work item (pure-pursuit)."""
    import numpy as np

    import mdnex
    from mdnex.eval.guard import guard_for
    from mdnex.metrics.rollout import BatchRollout
    from mdnex.metrics.rules import load_rules
    from mdnex.plugin import load_model
    from mdnex.sim.contract import episode_info
    from mdnex.sim.observation import Actions
    from mdnex.synth.render import EpisodeRenderer

    rules = load_rules()
    d = mdnex.open_dataset(ds)
    eps = [d.episode(e) for e in ids[:16]]
    model = load_model("pure-pursuit")
    t0 = time.perf_counter()
    sim = BatchRollout(eps, rules, model.inputs, camera_renderer=EpisodeRenderer)
    guard = guard_for(model.plugin, rules)
    guard.reset([episode_info(e, rules, model.privileged, sc.nav_route) for e, sc in zip(eps, sim.scenes)])
    t_setup = time.perf_counter() - t0
    t_obs = t_guard = t_step = t_model = 0.0
    steps = episode_steps = 0
    while not sim.done:
        a = time.perf_counter()
        rows = sim.query_rows()
        obs = sim.observations(rows)
        b = time.perf_counter()
        res = guard.act(obs)
        c = time.perf_counter()
        for r, reason in res.failures.items():
            sim.fail_episode(int(rows[r]), reason)
        if sim.done:
            break
        keep = np.array([k for k in range(len(rows)) if k not in res.failures], dtype=np.int64)
        sim.step(Actions(res.steer_rad[keep], res.speed_norm[keep]), rows[keep])
        e = time.perf_counter()
        t_obs += b - a
        t_model += res.latency_s
        t_guard += (c - b) - res.latency_s
        t_step += e - c
        steps += 1
        episode_steps += len(rows)
    harness = t_obs + t_guard + t_step
    return {"episodes": len(eps), "batched_steps": steps, "episode_steps": episode_steps,
            "setup_s": round(t_setup, 3),
            "harness_ms_per_batched_step": round(1e3 * harness / max(steps, 1), 3),
            "harness_us_per_episode_step": round(1e6 * harness / max(episode_steps, 1), 1),
            "observations_us_per_episode_step": round(1e6 * t_obs / max(episode_steps, 1), 1),
            "guard_us_per_episode_step": round(1e6 * t_guard / max(episode_steps, 1), 1),
            "sim_step_us_per_episode_step": round(1e6 * t_step / max(episode_steps, 1), 1),
            "model_us_per_episode_step": round(1e6 * t_model / max(episode_steps, 1), 1)}


def main(argv: list[str] | None = None) -> dict:
    import mdnex

    argv = argv or []
    ds = Path(argv[0]) if argv else Path(os.environ["MDNEX_BENCH_DATASET"]) if os.environ.get(
        "MDNEX_BENCH_DATASET") else _build_default()
    d = mdnex.open_dataset(ds)
    split = "test" if (d.episodes["split"] == "test").any() else "all"
    from mdnex.eval.episodes import select_episode_ids

    ids = select_episode_ids(d, split)
    root = Path(tempfile.mkdtemp(prefix="mdnex-bench-eval-"))
    try:
        out = {"dataset": str(ds), "split": split, "episodes": len(ids), "cpu_count": os.cpu_count(),
               "overhead": _overhead(ds, ids)}
        runs = {"local_1": _throughput(ds, split, len(ids), 1, "local", root),
                "local_1_in_process": _throughput(ds, split, len(ids), 1, "local", root, sandbox=False),
                "local_2": _throughput(ds, split, len(ids), 2, "local", root)}
        try:
            import ray  # noqa: F401
        except ImportError:
            runs["ray_2"] = "ray not installed"
        else:
            runs["ray_2_with_startup"] = _throughput(ds, split, len(ids), 2, "ray", root)
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
            try:
                runs["ray_2_prestarted"] = _throughput(ds, split, len(ids), 2, "ray", root)
            finally:
                ray.shutdown()
        base = runs["local_1"]["episodes_per_s"]
        out["throughput"] = runs
        out["ratio_vs_local_1"] = {k: round(v["episodes_per_s"] / base, 3) for k, v in runs.items()
                                   if isinstance(v, dict)}
        return out
    finally:
        shutil.rmtree(root, ignore_errors=True)
