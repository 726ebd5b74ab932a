"""Open-loop scoring in the evaluator: the metric core's open-loop rules per episode.

The predicted actions at the logged frames are scored by ``mdnex.metrics.openloop`` (action
errors against the expert labels; L2 and collisions of rollouts from every logged state, under
the ST-P3 and UniAD conventions). Each episode keeps JSON-able sums, so results of resumed or
split runs pool exactly (``pool_open_loop``).
"""

from __future__ import annotations

import numpy as np

from mdnex.eval.results import ResultStatus
from mdnex.metrics.adapter import scene_from_episode
from mdnex.metrics.config import metric_config
from mdnex.metrics.openloop import episode_open_loop, open_loop_record, pool_open_loop


def episode_metrics(ep, steer_rad: np.ndarray, speed_norm: np.ndarray, rules) -> dict:
    """Open-loop record of one stored episode; ``steer_rad``, ``speed_norm``: (T,) per frame (NaN = none)."""
    scene = scene_from_episode(ep, metric_config(rules))
    return open_loop_record(episode_open_loop(scene, steer_rad, speed_norm, rules), rules)


def episode_row(episode_id: str, rec: dict, rules) -> dict:
    """One per-episode row of means (what ``per_episode.parquet`` holds)."""
    return {"episode_id": episode_id, **pool_open_loop([rec], rules)}


def open_loop_summary(results, rules, ds) -> dict:
    """Summary of an open-loop ``mdnex evaluate`` run (episodes with a plugin fault count as failed)."""
    recs = [r.outcome["metrics"] for r in results
            if r.status == ResultStatus.OK and isinstance(r.outcome, dict) and "metrics" in r.outcome]
    return {"episodes": len(results), "episodes_scored": len(recs), "episodes_failed": len(results) - len(recs),
            "open_loop": pool_open_loop(recs, rules)}
