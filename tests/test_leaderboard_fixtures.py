"""Hand-made ``mdnex evaluate`` result folders for the leaderboard and report tests.

Imported by the other ``test_leaderboard_*`` / ``test_report_*`` modules; its own tests
check the helper writes what the loader expects.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from mdnex.eval.results import SCHEMA_VERSION, EpisodeResult, write_result
from mdnex.metrics.outcome import TERMINATIONS, EpisodeOutcome, Infraction
from mdnex.metrics.rules import load_rules

RULES_HASH = load_rules("v1").hash
"""The bundled v1 rules: collisions per episode come from its counted infractions (OFF_ROUTE is not one)."""
FINGERPRINT = "f" * 64


def _ci(x: np.ndarray) -> list[float]:
    if len(x) == 0:
        return [0.0, 0.0]
    rng = np.random.default_rng(1)
    boot = x[rng.integers(0, len(x), size=(2000, len(x)))].mean(axis=1)
    return [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]


def make_result(root: Path, model: str, success, *, collision=None, logs=None, sources=None,
                rules_version="1.0.0", rules_hash=RULES_HASH, fingerprint=FINGERPRINT,
                extra: dict | None = None, trajectories: bool = True, episode_ids=None,
                ablation: str | None = None, infraction_name: str = "OFF_ROUTE") -> Path:
    """Write summary.json + episodes/<id>.json (+ .parquet steps) for one model, through the
    evaluator's own records: a failed episode has one major ``infraction_name``, a colliding one a
    minor CONTACT."""
    out = Path(root) / model
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    s = np.asarray(success, dtype=bool)
    n = len(s)
    coll = np.zeros(n, bool) if collision is None else np.asarray(collision, dtype=bool)
    logs = [f"log{i // 2}" for i in range(n)] if logs is None else list(logs)
    sources = ["nuscenes" if i % 2 == 0 else "waymo" for i in range(n)] if sources is None else list(sources)
    ids = [f"ep{i:03d}" for i in range(n)] if episode_ids is None else list(episode_ids)
    spl = np.where(s, 0.8, 0.0)
    failed_as = infraction_name.lower() if infraction_name.lower() in TERMINATIONS else "timeout"
    infr_counts: dict[str, int] = {}
    for i, eid in enumerate(ids):
        infractions = []
        if not s[i]:
            infractions.append(Infraction(infraction_name, 30, 3.0, "major"))
        if coll[i]:
            infractions.append(Infraction("CONTACT", 20, 2.0, "minor", agent_id="car7", agent_class="vehicle"))
        for inf in infractions:
            infr_counts[inf.name] = infr_counts.get(inf.name, 0) + 1
        oc = EpisodeOutcome(
            episode_id=eid, log_id=logs[i], source=sources[i], tags=(), success=bool(s[i]), spl=float(spl[i]),
            goal_reached=bool(s[i]), termination="goal" if s[i] else failed_as, termination_step=49,
            termination_time_s=4.9, path_length_m=24.5, optimal_length_m=24.5, progress_ratio=1.0 if s[i] else 0.5,
            infractions=tuple(infractions), stale_share=0.0, queries=50, log_inconsistent=0,
            trajectory=np.zeros((50, 4)))
        t = np.arange(50)
        steps = pd.DataFrame({
            "step": t, "frame_index": t,
            "x_m": t * 0.5, "y_m": (0.0 if s[i] else 0.02) * t ** 2 / 10, "yaw_rad": np.zeros(50),
            "speed_mps": np.full(50, 5.0), "steer_rad": np.zeros(50), "speed_norm": np.full(50, 0.17),
            "explanation": [f"{model} keeps its lane" for _ in t],
        })
        write_result(out, EpisodeResult(eid, "closed-loop", oc, steps), {"model": model})
        if not trajectories:
            (out / "episodes" / f"{eid}.parquet").unlink()
    summary = {
        "schema_version": SCHEMA_VERSION, "rules_version": rules_version, "rules_hash": rules_hash,
        "dataset_fingerprint": fingerprint, "model": model, "episodes": n,
        "sr": float(s.mean()), "sr_ci95": _ci(s.astype(float)), "spl": float(spl.mean()), "spl_ci95": _ci(spl),
        "collision_rate": float(coll.mean()), "collision_rate_ci95": _ci(coll.astype(float)),
        "infractions": {k: v / n for k, v in infr_counts.items()}, **(extra or {}),
    }
    (out / "summary.json").write_text(json.dumps(summary))  # as written by hand: the reader validates it
    if ablation:
        (out / "ablation.json").write_text(json.dumps({"id": ablation}))
    return out


def test_make_result_roundtrip(tmp_path):
    from mdnex.leaderboard.results import load_result

    p = make_result(tmp_path, "m", [1, 0, 1, 1], collision=[0, 1, 0, 0])
    r = load_result(p)
    assert r.model == "m" and r.n_episodes == 4
    assert r.outcomes["success"].tolist() == [True, False, True, True]
    assert r.outcomes.loc[1, "infractions"] == ["OFF_ROUTE", "CONTACT"]
    assert r.trajectory("ep001")["x_m"].iloc[-1] == 24.5
