"""Open-loop metrics: predicted actions vs the expert labels on logged frames.

Per frame t the model sees the logged observation and predicts (steer_rad, speed_norm).
Action errors compare those with the labels. Trajectory errors roll the predictions of
frames t, t+1, ... forward with the rollout model from the logged state at t and compare
the rolled rear-axle positions with the logged ones at 0.5 s samples. Two nuScenes
conventions are reported under their own names, never mixed:

* ``l2_stp3_<h>s`` / ``cr_stp3_<h>s`` (ST-P3 / VAD "averaged"): mean over the samples
  0.5 s ... h s;
* ``l2_uniad_<h>s`` / ``cr_uniad_<h>s`` (UniAD "at time"): the value at h s.

Open-loop collision: the rolled ego box overlaps a logged agent box at the sample time;
samples where the logged ego box itself overlaps an agent are excluded (as UniAD/VAD do).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mdnex.geometry.boxes import obb_overlap, rear_axle_to_box
from mdnex.metrics.config import metric_config
from mdnex.metrics.rules import Rules
from mdnex.metrics.scene import Scene
from mdnex.sim import bicycle


def rollout_from_log(scene: Scene, steer_rad: np.ndarray, speed_norm: np.ndarray, horizon: int,
                     model: bicycle.RolloutModel) -> np.ndarray:
    """(T, horizon + 1, 4) states rolled from every logged frame t with the actions of frames t .. t+h-1.

    Actions past the last frame repeat the last one; rows are valid where t + horizon < T.
    """
    n = scene.n_frames
    st = np.asarray(steer_rad, np.float64)
    sp = np.clip(np.asarray(speed_norm, np.float64), 0.0, 1.0) * model.v_max_mps
    out = np.empty((n, horizon + 1, 4))
    s = scene.ego_log.copy()
    out[:, 0] = s
    idx = np.arange(n)
    for k in range(horizon):
        j = np.minimum(idx + k, n - 1)
        s = np.stack(bicycle.step(s[:, 0], s[:, 1], s[:, 2], s[:, 3], st[j], sp[j], scene.wheelbase_m, model), axis=1)
        out[:, k + 1] = s
    return out


def episode_open_loop(scene: Scene, steer_rad: np.ndarray, speed_norm: np.ndarray, rules: Rules) -> dict:
    """Per-sample open-loop arrays of one episode: action errors (T,) and trajectory errors (M, K).

    Returns {"steer_err", "speed_err": (T,) prediction - label over finite frames,
    "l2": (M, K) L2 [m] at the K sample times, "col": (M, K) bool, "col_valid": (M, K) bool}
    for the M start frames with a full horizon.
    """
    cfg = metric_config(rules)
    model = rules.rollout
    st = np.asarray(steer_rad, np.float64)
    sp = np.asarray(speed_norm, np.float64)
    if st.shape != (scene.n_frames,) or sp.shape != (scene.n_frames,):
        raise ValueError(f"episode {scene.episode_id}: need one prediction per frame ({scene.n_frames})")
    ok = np.isfinite(st) & np.isfinite(sp) & np.all(np.isfinite(scene.labels), axis=1)
    res = {"steer_err": (st - scene.labels[:, 0])[ok], "speed_err": (sp - scene.labels[:, 1])[ok]}
    every = int(round(cfg.open_loop_period_s / cfg.dt_s))
    horizon = int(round(max(cfg.open_loop_horizons_s) / cfg.dt_s))
    m = scene.n_frames - horizon
    if m <= 0:
        res.update(l2=np.zeros((0, horizon // every)), col=np.zeros((0, horizon // every), bool),
                   col_valid=np.zeros((0, horizon // every), bool))
        return res
    # a NaN prediction cannot be rolled: hold the label there (it is still counted in the action errors)
    st_r = np.where(np.isfinite(st), st, scene.labels[:, 0])
    sp_r = np.where(np.isfinite(sp), sp, scene.labels[:, 1])
    roll = rollout_from_log(scene, st_r, sp_r, horizon, model)[:m]
    ks = np.arange(every, horizon + 1, every)
    fut = np.arange(m)[:, None] + ks[None]                                    # (M, K) frame of each sample
    pred = roll[:, ks]                                                         # (M, K, 4)
    res["l2"] = np.hypot(pred[..., 0] - scene.ego_log[fut, 0], pred[..., 1] - scene.ego_log[fut, 1])
    cx, cy = rear_axle_to_box(pred[..., 0], pred[..., 1], pred[..., 2], scene.rear_axle_to_center_m)
    bx = scene.agent_boxes[fut]                                                # (M, K, A, 5)
    ov = obb_overlap(cx[..., None], cy[..., None], pred[..., 2:3], scene.length_m, scene.width_m,
                     bx[..., 0], bx[..., 1], bx[..., 2], bx[..., 3], bx[..., 4]) & scene.agent_valid[fut]
    res["col"] = ov.any(axis=-1)
    res["col_valid"] = ~scene.log_contact[fut].any(axis=-1)
    return res


def open_loop_record(arrays: dict, rules: Rules) -> dict:
    """JSON-able sums and counts of one episode's :func:`episode_open_loop` arrays.

    Records of many episodes (or of runs resumed later) pool exactly with :func:`pool_open_loop`.
    """
    cfg = metric_config(rules)
    se, pe = arrays["steer_err"], arrays["speed_err"]
    l2, col, valid = arrays["l2"], arrays["col"], arrays["col_valid"]
    rec = {"frames": int(len(se)), "samples": int(len(l2)),
           "sum_steer_abs": float(np.abs(se).sum()), "sum_steer_sq": float((se ** 2).sum()),
           "sum_speed_norm_abs": float(np.abs(pe).sum()), "sum_speed_norm_sq": float((pe ** 2).sum())}
    for h in cfg.open_loop_horizons_s:
        k = int(round(h / cfg.open_loop_period_s))  # samples up to h
        tag = f"{h:g}s"
        rec[f"sum_l2_stp3_{tag}"] = float(l2[:, :k].mean(axis=1).sum()) if len(l2) else 0.0
        rec[f"sum_l2_uniad_{tag}"] = float(l2[:, k - 1].sum()) if len(l2) else 0.0
        rec[f"col_stp3_{tag}"] = int((col[:, :k] & valid[:, :k]).sum())
        rec[f"valid_stp3_{tag}"] = int(valid[:, :k].sum())
        rec[f"col_uniad_{tag}"] = int((col[:, k - 1] & valid[:, k - 1]).sum()) if len(l2) else 0
        rec[f"valid_uniad_{tag}"] = int(valid[:, k - 1].sum()) if len(l2) else 0
    return rec


def pool_open_loop(records: Sequence[dict], rules: Rules) -> dict:
    """Means over :func:`open_loop_record` records: action errors over frames, L2 [m] and
    collision rates over start samples (frame-weighted, as the nuScenes literature pools)."""
    cfg = metric_config(rules)
    nan = float("nan")

    def total(key: str) -> float:
        return float(sum(r[key] for r in records))

    n, m = total("frames") if records else 0, total("samples") if records else 0
    v_max = rules.rollout.v_max_mps
    out = {"frames": int(n), "samples": int(m),
           "steer_mae_rad": total("sum_steer_abs") / n if n else nan,
           "steer_mse_rad2": total("sum_steer_sq") / n if n else nan,
           "speed_norm_mae": total("sum_speed_norm_abs") / n if n else nan,
           "speed_norm_mse": total("sum_speed_norm_sq") / n if n else nan,
           "speed_mae_mps": total("sum_speed_norm_abs") * v_max / n if n else nan}
    for h in cfg.open_loop_horizons_s:
        tag = f"{h:g}s"
        out[f"l2_stp3_{tag}_m"] = total(f"sum_l2_stp3_{tag}") / m if m else nan
        out[f"l2_uniad_{tag}_m"] = total(f"sum_l2_uniad_{tag}") / m if m else nan
        for conv in ("stp3", "uniad"):
            valid = total(f"valid_{conv}_{tag}")
            out[f"cr_{conv}_{tag}"] = total(f"col_{conv}_{tag}") / valid if valid else nan
    return out
