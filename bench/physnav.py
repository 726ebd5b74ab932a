"""PhysNav-DG's two branches, ablated: ``python -m bench physnav DATASET [--split test] [--agents log|reactive]
[--out DIR]``.

Evaluates ``physnav-dg`` closed loop (log agents by default) three times on the split: both branches, with
the filter off (raw sensors) and with the semantic branch off (no camera cues), and reports SR and
collision rate with 95 % log-level bootstrap CIs on the whole split and on two subsets:

- **degraded-sensor episodes**: at least :data:`DEGRADED_SHARE` of the frames in urban-canyon GNSS
  stretches (:func:`mdnex.sim.sensors.episode_noise`, a function of the episode id alone);
- **interactive episodes**: a scenario other than ``nominal`` / ``unlabelled``.

Each ablation's effect is the paired difference (ablated minus full) with its log-level paired
bootstrap CI. Evaluations are written under ``--out`` (default: a fresh temporary folder) and reused
by a rerun.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import pandas as pd

DEGRADED_SHARE = 0.2
VARIANTS = {"full": {}, "filter_off": {"filter": False}, "semantic_off": {"semantic": False}}


def _episode_table(out: Path) -> pd.DataFrame:
    from mdnex.metrics.config import metric_config
    from mdnex.metrics.rules import load_rules

    counts = set(metric_config(load_rules()).collision_rate_counts)
    d = pd.read_parquet(out / "episodes.parquet")
    d["collision"] = [float(bool(counts & set(x))) for x in d["infractions"]]
    d["sr"] = d["success"].astype(float)
    return d.set_index("episode_id")


def _subsets(ds, ids: list[str]) -> dict[str, list[str]]:
    from mdnex.sim.sensors import episode_noise

    eps = ds.episodes.set_index("episode_id").loc[ids]
    share = {e: float(episode_noise(e, int(eps.at[e, "n_frames"]), float(eps.at[e, "dt_s"])).degraded.mean())
             for e in ids}
    scen = eps["scenario"].astype(str) if "scenario" in eps else pd.Series("unlabelled", index=eps.index)
    return {"all": ids, "degraded_sensors": [e for e in ids if share[e] >= DEGRADED_SHARE],
            "interactive": [e for e in ids if scen[e] not in ("nominal", "unlabelled")]}


def _stats(tables: dict[str, pd.DataFrame], ids: list[str], logs: pd.Series) -> dict:
    from mdnex.metrics.bootstrap import cluster_bootstrap, paired_differences, rules_settings

    settings = rules_settings()  # the evaluations ran under the default rules
    clusters = logs.loc[ids].tolist()
    out = {}
    full = tables["full"].loc[ids]
    full_vals = {"sr": full["sr"].to_numpy(), "collision_rate": full["collision"].to_numpy()}
    for name, t in tables.items():
        t = t.loc[ids]
        row = {"episodes": len(ids)}
        vals = {"sr": t["sr"].to_numpy(), "collision_rate": t["collision"].to_numpy()}
        ci = cluster_bootstrap(vals, clusters, settings)
        for k, v in vals.items():
            row[k], row[f"{k}_ci95"] = float(v.mean()), ci[k]
        if name != "full":
            diffs = paired_differences(vals, full_vals, clusters, settings)
            row["minus_full"] = {k: {"delta": d.delta, "ci95": list(d.ci95)} for k, d in diffs.items()}
        out[name] = row
    return out


def main(argv: list[str]) -> dict:
    import mdnex
    from mdnex.eval import EvalConfig, evaluate
    from mdnex.plugin import ModelSpec

    ap = argparse.ArgumentParser(prog="python -m bench physnav")
    ap.add_argument("dataset")
    ap.add_argument("--split", default="test")
    ap.add_argument("--agents", default="log", choices=("log", "reactive"))
    ap.add_argument("--out", default=None, help="Evaluation folders go here (reused by a rerun).")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="mdnex-bench-physnav-"))
    ds = mdnex.open_dataset(args.dataset)
    tables, walls = {}, {}
    for name, kwargs in VARIANTS.items():
        t0 = time.perf_counter()
        evaluate(args.dataset, ModelSpec.of("physnav-dg", kwargs=kwargs), out / name,
                 EvalConfig(split=args.split, quiet=True, agents=args.agents))
        walls[name] = round(time.perf_counter() - t0, 1)
        tables[name] = _episode_table(out / name)
    ids = sorted(tables["full"].index)
    logs = tables["full"]["log_id"].astype(str)
    return {"dataset_fingerprint": ds.fingerprint, "split": args.split, "agents": args.agents,
            "degraded_share_min": DEGRADED_SHARE, "wall_s": walls, "out": str(out),
            "subsets": {k: _stats(tables, v, logs) for k, v in _subsets(ds, ids).items() if v}}
