"""Open-loop metrics: predicted actions at the logged frames against the expert and the log.

Per frame t the model's action (steer_rad, speed_norm) is compared with the expert label
(MAE/MSE). Displacement: from the logged state at every start frame t, the predicted
actions a_t .. a_{t+h-1} are rolled forward with the benchmark's rollout model and
compared with the logged positions (L2 [m]) at horizons 1, 2, 3 s (rules
``open_loop.horizons_s``), under both nuScenes conventions:

* ``l2_uniad_<H>s_m``: the error at time H (UniAD "at-time" convention);
* ``l2_stp3_<H>s_m``: the mean error over the 2 Hz samples 0.5 s .. H (ST-P3 / VAD convention).

Start frames are pooled over all episodes (frame-weighted, as the nuScenes literature does).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from mdnex.sim import bicycle

FRAME_COLUMNS = ["frame_index", "x_m", "y_m", "yaw_rad", "speed_mps", "steer_rad", "speed_norm"]


def horizons_s(rules) -> tuple[float, ...]:
    raw = getattr(rules, "raw", {}) or {}
    return tuple(float(h) for h in (raw.get("open_loop", {}) or {}).get("horizons_s", (1.0, 2.0, 3.0)))


def rollout_errors(frames: pd.DataFrame, steer: np.ndarray, speed_norm: np.ndarray, wheelbase_m: float,
                   rules, horizon_steps: int) -> np.ndarray:
    """L2 errors [m], (T, horizon_steps): row t = start frame t, column k = error after k+1 steps.

    Only start frames with ``t + horizon_steps`` inside the episode are returned (T may be 0).
    """
    model = rules.rollout
    n = len(frames)
    t_count = n - horizon_steps
    if t_count <= 0:
        return np.zeros((0, horizon_steps))
    x0 = frames["x_m"].to_numpy(float)
    y0 = frames["y_m"].to_numpy(float)
    yaw0 = frames["yaw_rad"].to_numpy(float)
    v0 = frames["speed_mps"].to_numpy(float)
    starts = np.arange(t_count)
    x, y, yaw, v = x0[starts], y0[starts], yaw0[starts], v0[starts]
    err = np.empty((t_count, horizon_steps))
    for k in range(horizon_steps):  # vectorised over all start frames
        j = starts + k
        x, y, yaw, v = bicycle.step(x, y, yaw, v, steer[j], speed_norm[j] * model.v_max_mps, wheelbase_m, model)
        err[:, k] = np.hypot(x - x0[j + 1], y - y0[j + 1])
    return err


def episode_metrics(frames: pd.DataFrame, steer: np.ndarray, speed_norm: np.ndarray, wheelbase_m: float,
                    rules) -> dict:
    """Per-episode open-loop sums and counts (pooled later) plus per-episode means."""
    steer = np.asarray(steer, float)
    speed_norm = np.asarray(speed_norm, float)
    es = frames["steer_rad"].to_numpy(float)
    ev = frames["speed_norm"].to_numpy(float)
    v_max = rules.rollout.v_max_mps
    d_steer, d_speed = steer - es, speed_norm - ev
    out = {"frames": int(len(frames)),
           "sum_steer_abs": float(np.abs(d_steer).sum()), "sum_steer_sq": float((d_steer**2).sum()),
           "sum_speed_norm_abs": float(np.abs(d_speed).sum()), "sum_speed_norm_sq": float((d_speed**2).sum()),
           "sum_speed_abs_mps": float(np.abs(d_speed).sum() * v_max)}
    dt = rules.rollout.dt_s
    hs = horizons_s(rules)
    half = int(round(0.5 / dt))
    for h in hs:
        k = int(round(h / dt))
        err = rollout_errors(frames, steer, speed_norm, wheelbase_m, rules, k)
        tag = f"{h:g}s"
        out[f"n_{tag}"] = int(len(err))
        out[f"sum_l2_uniad_{tag}"] = float(err[:, k - 1].sum()) if len(err) else 0.0
        cols = np.arange(half, k + 1, half) - 1
        out[f"sum_l2_stp3_{tag}"] = float(err[:, cols].mean(axis=1).sum()) if len(err) else 0.0
    return out


def pooled(per_episode: Sequence[dict], rules) -> dict:
    """Frame-weighted means over episodes of :func:`episode_metrics` records."""
    n = sum(p["frames"] for p in per_episode)
    if n == 0:
        return {"frames": 0}

    def total(key: str) -> float:
        return float(sum(p[key] for p in per_episode))

    res = {"frames": int(n),
           "steer_mae_rad": total("sum_steer_abs") / n, "steer_mse_rad2": total("sum_steer_sq") / n,
           "speed_norm_mae": total("sum_speed_norm_abs") / n, "speed_norm_mse": total("sum_speed_norm_sq") / n,
           "speed_mae_mps": total("sum_speed_abs_mps") / n}
    for h in horizons_s(rules):
        tag = f"{h:g}s"
        m = sum(p[f"n_{tag}"] for p in per_episode)
        res[f"l2_uniad_{tag}_m"] = total(f"sum_l2_uniad_{tag}") / m if m else None
        res[f"l2_stp3_{tag}_m"] = total(f"sum_l2_stp3_{tag}") / m if m else None
    return res


def episode_row(episode_id: str, rec: dict, rules) -> dict:
    """One per-episode row of means (what ``per_episode.parquet`` holds)."""
    row = {"episode_id": episode_id}
    row.update(pooled([rec], rules))
    return row


def open_loop_summary(results, rules, ds) -> dict:
    """Summary of an open-loop ``mdnex evaluate`` run (episodes with a plugin fault count as failed)."""
    recs = [r.outcome["metrics"] for r in results
            if r.status == "ok" and isinstance(r.outcome, dict) and "metrics" in r.outcome]
    return {"episodes": len(results), "episodes_scored": len(recs), "episodes_failed": len(results) - len(recs),
            "open_loop": pooled(recs, rules)}
