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

from typing import Sequence

import numpy as np

from mdnex.metrics.boxes import obb_overlap, rear_axle_to_box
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


def summarize_open_loop(per_episode: Sequence[dict], rules: Rules) -> dict:
    """Pool per-episode arrays into MSE/MAE and L2 / collision rates under both conventions."""
    cfg = metric_config(rules)
    cat = (lambda k: np.concatenate([p[k] for p in per_episode]) if per_episode else np.zeros(0))
    se, pe = cat("steer_err"), cat("speed_err")
    out = {"frames": int(len(se)),
           "steer_mse": float(np.mean(se ** 2)) if len(se) else float("nan"),
           "steer_mae": float(np.mean(np.abs(se))) if len(se) else float("nan"),
           "speed_norm_mse": float(np.mean(pe ** 2)) if len(pe) else float("nan"),
           "speed_norm_mae": float(np.mean(np.abs(pe))) if len(pe) else float("nan")}
    l2, col, valid = cat("l2"), cat("col"), cat("col_valid")
    out["samples"] = int(len(l2))
    every = cfg.open_loop_period_s
    for h in cfg.open_loop_horizons_s:
        k = int(round(h / every))  # samples up to h
        tag = f"{h:g}s"
        if not len(l2):
            for name in ("l2_stp3_", "l2_uniad_", "cr_stp3_", "cr_uniad_"):
                out[name + tag] = float("nan")
            continue
        out[f"l2_stp3_{tag}"] = float(l2[:, :k].mean())
        out[f"l2_uniad_{tag}"] = float(l2[:, k - 1].mean())
        v = valid[:, :k]
        out[f"cr_stp3_{tag}"] = float((col[:, :k] & v).sum() / max(v.sum(), 1))
        vk = valid[:, k - 1]
        out[f"cr_uniad_{tag}"] = float((col[:, k - 1] & vk).sum() / max(vk.sum(), 1))
    out["rules_version"] = rules.version
    out["rules_hash"] = rules.hash
    return out
