"""Hand-made ``mdnex evaluate`` result folders for the leaderboard and report tests.

Imported by the other ``test_leaderboard_*`` / ``test_report_*`` modules; its own tests
check the helper writes what the loader expects.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

RULES_HASH = "a" * 64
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
                ablation: str | None = None, infraction_name: str = "OFF_ROAD") -> Path:
    """Write summary.json + episodes/<id>.json (+ .parquet trajectories) for one model."""
    out = Path(root) / model
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    s = np.asarray(success, dtype=bool)
    n = len(s)
    coll = np.zeros(n, bool) if collision is None else np.asarray(collision, dtype=bool)
    logs = [f"log{i // 2}" for i in range(n)] if logs is None else list(logs)
    sources = ["nuscenes" if i % 2 == 0 else "waymo" for i in range(n)] if sources is None else list(sources)
    ids = [f"ep{i:03d}" for i in range(n)] if episode_ids is None else list(episode_ids)
    spl = np.where(s, 0.8, 0.0)
    infr_counts: dict[str, int] = {}
    for i, eid in enumerate(ids):
        infractions = []
        if not s[i]:
            infractions.append({"name": infraction_name, "frame_index": 30, "time_s": 3.0, "agent_id": None,
                                "severity": "major"})
        if coll[i]:
            infractions.append({"name": "CONTACT", "frame_index": 20, "time_s": 2.0, "agent_id": "car7",
                                "severity": "minor"})
        for inf in infractions:
            infr_counts[inf["name"]] = infr_counts.get(inf["name"], 0) + 1
        rec = {"episode_id": eid, "success": bool(s[i]), "spl": float(spl[i]), "collision": bool(coll[i]),
               "source": sources[i], "log_id": logs[i], "infractions": infractions,
               "termination": "goal" if s[i] else "major_infraction"}
        (out / "episodes" / f"{eid}.json").write_text(json.dumps(rec))
        if trajectories:
            t = np.arange(50)
            steps = pd.DataFrame({
                "step": t, "frame_index": t, "t_s": t * 0.1,
                "x_m": t * 0.5, "y_m": (0.0 if s[i] else 0.02) * t ** 2 / 10, "yaw_rad": np.zeros(50),
                "speed_mps": np.full(50, 5.0), "steer_rad": np.zeros(50), "speed_norm": np.full(50, 0.17),
                "explanation": [f"{model} keeps its lane" for _ in t],
            })
            steps.to_parquet(out / "episodes" / f"{eid}.parquet")
    summary = {
        "sr": float(s.mean()), "sr_ci95": _ci(s.astype(float)), "spl": float(spl.mean()), "spl_ci95": _ci(spl),
        "collision_rate": float(coll.mean()), "collision_rate_ci95": _ci(coll.astype(float)),
        "episodes": n, "infractions": {k: v / n for k, v in infr_counts.items()},
        "rules_version": rules_version, "rules_hash": rules_hash, "dataset_fingerprint": fingerprint,
        "model": model, **(extra or {}),
    }
    (out / "summary.json").write_text(json.dumps(summary))
    if ablation:
        (out / "ablation.json").write_text(json.dumps({"id": ablation}))
    return out


def test_make_result_roundtrip(tmp_path):
    from mdnex.leaderboard.results import load_result

    p = make_result(tmp_path, "m", [1, 0, 1, 1], collision=[0, 1, 0, 0])
    r = load_result(p)
    assert r.model == "m" and r.n_episodes == 4
    assert r.outcomes["success"].tolist() == [True, False, True, True]
    assert r.outcomes.loc[1, "infractions"] == ["OFF_ROAD", "CONTACT"]
    assert r.trajectory("ep001")["x_m"].iloc[-1] == 24.5
