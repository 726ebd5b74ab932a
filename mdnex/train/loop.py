"""Training loop of XYZ-Drive: deterministic batches, AdamW, resumable safetensors state, loss curve.

Batches are drawn with ``numpy.random.default_rng([seed, step])``, so a resumed run sees
exactly the batches an uninterrupted one would. Half of each batch are anchor samples,
the other half their next query frames (the smoothness pairs).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import mdnex
from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.io.atomic import replace_dir
from mdnex.io.training_lineage import training_lineage
from mdnex.metrics.config import ROUTE_LOGGED, ROUTE_NAVIGATION, metric_config
from mdnex.metrics.rules import load_rules
from mdnex.models.xyz_drive import build_model
from mdnex.models.xyz_drive.checkpoint import load_checkpoint, save_checkpoint
from mdnex.models.xyz_drive.config import XYZDriveConfig
from mdnex.models.xyz_drive.monitor import contact_labels, footprint_corners, monitor_inputs, rollout_ego
from mdnex.models.xyz_drive.tokenizer import encode_batch
from mdnex.train import bddx
from mdnex.train import losses as L
from mdnex.train.bddx import check_resume, explanation_step
from mdnex.train.curve import draw_loss_curve
from mdnex.train.data import SampleSet, SampleSpec, build_samples, select_episodes


@dataclass(frozen=True)
class TrainOptions:
    """Optimisation settings (the model recipe lives in :class:`XYZDriveConfig`)."""

    epochs: float = 1.0
    max_steps: int | None = None
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 20
    grad_clip: float = 1.0
    split: str | None = C.Split.TRAIN.value
    frame_stride: int = 1
    save_every: int = 100
    log_every: int = 10
    threads: int | None = None
    monitor_perturb_rad: float = 0.35
    recovery_share: float = 0.5          # anchors (and their pair partners) shifted off the logged path
    recovery_lateral_m: float = 1.5      # |dy| <= this
    recovery_yaw_rad: float = 0.2        # |dyaw| <= this
    speed_recovery_share: float = 0.3    # anchors whose ego speed input is scaled (label kept)
    speed_recovery_range: tuple[float, float] = (0.3, 1.3)
    speed_recovery_offset_mps: tuple[float, float] = (-1.5, 1.5)
    """Those anchors' ego speed input also gets an offset drawn from this range [m/s] (the result clipped at 0):
    a factor alone leaves a standing ego standing, so without it the model never learns to stop from a creep.
    Zero-mean, as a one-sided (0, 2) m/s offset taught the residual speed head to brake everywhere (val)."""
    route_inputs: str = ROUTE_LOGGED
    """``logged``: the stored (logged-path) next waypoint and BEV route layer, consistent with the expert
    labels, which follow the logged path; ``navigation``: those of the rules' navigation route, as the
    closed loop gives them (:mod:`mdnex.train.navigation`). Chosen on the val split (docs/training.md)."""
    explanations_from: str | None = None
    """A BDD-X dataset whose map-less train-split episodes add explanation-only samples
    (:mod:`mdnex.train.bddx`, docs/bddx.md); None = none."""

    def __post_init__(self) -> None:
        if self.route_inputs not in (ROUTE_NAVIGATION, ROUTE_LOGGED):
            raise ValueError(f"TrainOptions.route_inputs must be {ROUTE_NAVIGATION!r} or {ROUTE_LOGGED!r}")
        if self.batch_size < 2 or self.lr <= 0 or self.epochs <= 0:
            raise ValueError("TrainOptions: batch_size >= 2, lr > 0 and epochs > 0 are required")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError("TrainOptions.max_steps must be >= 1")


CHECKPOINT_FILE = "model.safetensors"
"""A checkpoint given as a folder (no ``.safetensors`` suffix) holds this file plus its sidecars."""


def layout(out: str | os.PathLike) -> tuple[Path, Path, tuple[Path, Path] | None]:
    """(final weights file, working weights file, (work dir, final dir) or None) for ``--out``.

    A ``*.safetensors`` path is written in place. Any other path is a checkpoint folder, built
    in ``<out>.partial/`` and renamed to ``<out>/`` when training ends, so an interrupted run
    never leaves a folder that looks finished.
    """
    out = Path(out)
    if out.suffix == ".safetensors":
        return out, out, None
    work = out.with_name(out.name + ".partial")
    return out / CHECKPOINT_FILE, work / CHECKPOINT_FILE, (work, out)


def state_path(out: Path) -> Path:
    return out.with_name(out.stem + ".train.safetensors")


def curve_path(out: Path) -> Path:
    return out.with_name(out.stem + ".loss.png")


def _lr_at(step: int, total: int, opt: TrainOptions) -> float:
    if step < opt.warmup_steps:
        return opt.lr * (step + 1) / opt.warmup_steps
    p = (step - opt.warmup_steps) / max(1, total - opt.warmup_steps)
    return opt.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def _pick(samples: SampleSet, rng: np.random.Generator, batch_size: int) -> tuple[np.ndarray, int, np.ndarray]:
    """Anchors + their next frames. Returns (indices, n_anchors, mask of anchors that have a pair)."""
    nxt = samples.a["next"]
    half = batch_size // 2
    anchors = rng.choice(len(samples), size=min(half, len(samples)), replace=len(samples) < half)
    has = nxt[anchors] >= 0
    return np.concatenate([anchors, nxt[anchors][has]]), len(anchors), has


def _shifts(rng: np.random.Generator, n_anchor: int, has_pair: np.ndarray, opt: TrainOptions) -> np.ndarray:
    """(B, 4) recovery shifts (dy, dyaw, speed factor, speed offset): a share of the anchors, copied to their
    pair partners."""
    on = rng.random(n_anchor) < opt.recovery_share
    sh = np.c_[rng.uniform(-opt.recovery_lateral_m, opt.recovery_lateral_m, n_anchor),
               rng.uniform(-opt.recovery_yaw_rad, opt.recovery_yaw_rad, n_anchor)] * on[:, None]
    fast = rng.random(n_anchor) < opt.speed_recovery_share
    scale = np.where(fast, rng.uniform(*opt.speed_recovery_range, n_anchor), 1.0)
    offset = np.where(fast, rng.uniform(*opt.speed_recovery_offset_mps, n_anchor), 0.0)
    sh = np.c_[sh, scale, offset]
    return np.concatenate([sh, sh[has_pair]])


def monitor_step(model, batch: dict, rng: np.random.Generator, rules, perturb_rad: float) -> torch.Tensor:
    """BCE of the collision monitor on the expert action and a perturbed one per sample."""
    act = batch["action"].cpu().numpy().astype(np.float64)
    ego = batch["ego"].cpu().numpy().astype(np.float64)
    veh = batch["vehicle"].cpu().numpy().astype(np.float64)
    b = len(act)
    steer = np.concatenate([act[:, 0], np.clip(act[:, 0] + rng.uniform(-perturb_rad, perturb_rad, b),
                                               -rules.max_steer_rad, rules.max_steer_rad)])
    speed = np.concatenate([act[:, 1], np.clip(act[:, 1] * rng.uniform(0.5, 1.5, b), 0, 1)])
    v0 = np.tile(ego[:, 0], 2)
    geo = np.tile(veh[:, :3], (2, 1))
    bev = np.concatenate([batch["bev_full"], batch["bev_full"]])
    poses = rollout_ego(v0, steer, speed, np.tile(veh[:, 3], 2), rules)
    corners = footprint_corners(poses, geo)
    y = contact_labels(bev, corners)
    img, sc = monitor_inputs(bev, corners, v0, steer, speed)
    logit = model.monitor(torch.from_numpy(img), torch.from_numpy(sc))
    return torch.nn.functional.binary_cross_entropy_with_logits(logit, torch.from_numpy(y.astype(np.float32))), y


def compute_losses(model, samples: SampleSet, idx: np.ndarray, n_anchor: int, has_pair: np.ndarray,
                   rules, rng: np.random.Generator, opt: TrainOptions) -> tuple[torch.Tensor, dict]:
    c: XYZDriveConfig = model.config
    shift = _shifts(rng, n_anchor, has_pair, opt) if opt.recovery_share > 0 else None
    if shift is not None and "on_policy" in samples.a:
        # on-policy samples (mdnex.train.dagger) are labelled at the state they were visited in: never shifted
        shift[samples.a["on_policy"][idx]] = (0.0, 0.0, 1.0, 0.0)
    batch = samples.batch(idx, shift=shift, max_steer_rad=c.max_steer_rad)
    texts = [samples.texts[i] for i in idx]
    ids, mask = encode_batch(model.tokenizer, texts, c.explanation_max_tokens, add_eos=True)
    ids_t, mask_t = torch.from_numpy(ids), torch.from_numpy(mask)
    out = model(batch, ids_t if c.w_explain > 0 else None)
    pred = L.action_vector(out["steer_rad"], out["speed_norm"], c.max_steer_rad)
    label = L.action_vector(batch["action"][:, 0], batch["action"][:, 1], c.max_steer_rad)
    terms = {"act": L.act_loss(pred, label)}
    anchors_with_pair = torch.from_numpy(np.nonzero(has_pair)[0])
    terms["smooth"] = L.smooth_loss(pred[anchors_with_pair], pred[n_anchor:])
    coll, hard = L.collision_loss(out["steer_rad"], out["speed_norm"], batch["ego"], batch["vehicle"],
                                  batch["obstacles"], rules, expert=batch["action"])
    terms["coll"] = coll
    terms["explain"] = L.explain_loss(out["expl_logits"], ids_t, mask_t) if "expl_logits" in out else pred.new_zeros(())
    terms["conf"] = L.confidence_loss(out["conf_logit"], pred, label)
    mon, y = monitor_step(model, batch, rng, rules, opt.monitor_perturb_rad)
    terms["monitor"] = mon
    total = (terms["act"] + c.w_smooth * terms["smooth"] + c.w_coll * terms["coll"]
             + c.w_explain * terms["explain"] + c.w_conf * terms["conf"] + terms["monitor"])
    stats = {k: float(v.detach()) for k, v in terms.items()}
    stats["total"] = float(total.detach())
    stats["hard_contact_rate"] = float(hard.float().mean())
    stats["monitor_pos_rate"] = float(y.mean())
    return total, stats


def _save_state(out: Path, model, optim, step: int, meta: dict) -> None:
    extra = {}
    names = {id(p): n for n, p in model.named_parameters()}
    for group in optim.param_groups:
        for p in group["params"]:
            st = optim.state.get(p)
            if st:
                n = names[id(p)]
                extra[f"_train.exp_avg.{n}"] = st["exp_avg"]
                extra[f"_train.exp_avg_sq.{n}"] = st["exp_avg_sq"]
                extra[f"_train.step.{n}"] = torch.as_tensor(st["step"], dtype=torch.float64).reshape(1)
    save_checkpoint(state_path(out), model, {**meta, "step": step}, extra)


def _load_state(out: Path, model, optim) -> tuple[int, dict]:
    saved, side, extra = load_checkpoint(state_path(out))
    if saved.config != model.config:
        raise MdnexError(state_path(out), "resume state was made with another config; remove it or change --out")
    model.load_state_dict(saved.state_dict())
    params = dict(model.named_parameters())
    for n, p in params.items():
        if f"exp_avg.{n}" in extra:
            optim.state[p] = {"exp_avg": extra[f"exp_avg.{n}"], "exp_avg_sq": extra[f"exp_avg_sq.{n}"],
                              "step": extra[f"step.{n}"].reshape(()).float()}
    return int(side["step"]), side


def sample_spec(config: XYZDriveConfig, options: TrainOptions, rules) -> SampleSpec:
    """What the training samples of ``config`` hold under ``options`` and ``rules`` (camera size,
    frame stride, collision-horizon steps, route inputs)."""
    nav_cfg = metric_config(rules) if options.route_inputs == ROUTE_NAVIGATION else None
    return SampleSpec(image_px=config.vision.image_px, frame_stride=options.frame_stride,
                      horizon_steps=int(round(config.coll_horizon_s / rules.rollout.dt_s)), navigation=nav_cfg)


def train(dataset_path: str | os.PathLike, config: XYZDriveConfig, out: str | os.PathLike,
          options: TrainOptions = TrainOptions(), resume: bool = True, command: str = "",
          log: Callable[[str], None] = print, samples: SampleSet | None = None,
          extra_samples: SampleSet | None = None, init_checkpoint: str | os.PathLike | None = None,
          extra_meta: dict | None = None) -> dict:
    """Train and write the checkpoint (weights-only safetensors + JSON), its resume state
    ``*.train.safetensors`` and the loss curve ``*.loss.png`` (see :func:`layout`). Returns the sidecar dict.

    ``samples``: the logged samples of the selected episodes when the caller built them already
    (:func:`build_samples` with this run's spec); ``extra_samples``: samples appended to them (the
    on-policy samples of :mod:`mdnex.train.dagger`); ``init_checkpoint``: start from these weights
    (same config) instead of a fresh initialisation; ``extra_meta``: more sidecar keys."""
    final_ckpt, out, dirs = layout(out)
    if options.threads:
        torch.set_num_threads(options.threads)
    torch.manual_seed(config.seed)
    all_rules = load_rules()
    rules = all_rules.rollout
    ds = mdnex.open_dataset(dataset_path)
    ids = select_episodes(ds, options.split, config.train_fraction, config.seed)
    spec = sample_spec(config, options, all_rules)
    t0 = time.time()
    if samples is None:
        samples = build_samples(ds, ids, spec)
        log(f"{len(samples)} samples from {len(ids)} episodes ({time.time() - t0:.1f} s)")
    n_logged = len(samples)
    xs, xlin = None, None
    if options.explanations_from:
        bddx.check_config(config)
        xs, xlin = bddx.explanation_samples(options.explanations_from, spec, log=log)
    if extra_samples is not None and len(extra_samples):
        from mdnex.train.dagger import concat_samples  # here: mdnex.train.dagger imports this module

        samples = concat_samples([samples, extra_samples])
        log(f"{n_logged} logged + {len(extra_samples)} on-policy samples")
    model = build_model(config)
    if init_checkpoint is not None:
        init, _, _ = load_checkpoint(init_checkpoint)
        if init.config != config:
            raise MdnexError(init_checkpoint, "was made with another config; pass the same --config and --seed")
        model.load_state_dict(init.state_dict())
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=options.lr, weight_decay=options.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(samples) / options.batch_size))
    total = int(math.ceil(options.epochs * steps_per_epoch))
    if options.max_steps is not None:  # wins over epochs
        total = options.max_steps
    meta = {"dataset": str(dataset_path), **training_lineage(ds, ids), "command": command,
            "split": options.split, "episodes": len(ids), "samples": len(samples), "total_steps": total,
            "options": asdict(options), **(extra_meta or {})}
    if extra_samples is not None:
        meta["logged_samples"] = n_logged
    if xlin is not None:
        meta["explanations_from"] = xlin
    if init_checkpoint is not None:
        meta["init_checkpoint"] = str(init_checkpoint)
    step, history = 0, []
    if resume and dirs is not None and not state_path(out).exists() and state_path(final_ckpt).exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(state_path(final_ckpt), state_path(out))     # continue a finished folder checkpoint
        shutil.copy2(state_path(final_ckpt).with_suffix(".json"), state_path(out).with_suffix(".json"))
    if resume and state_path(out).exists():
        step, side = _load_state(out, model, optim)
        history = side.get("history", [])
        if side.get("dataset_fingerprint") != ds.fingerprint:
            raise MdnexError(state_path(out), "resume state was made on another dataset; remove it or change --out")
        if options.explanations_from or side.get("explanations_from"):
            check_resume(side, xlin, state_path(out))
        log(f"resumed at step {step}")
    t_start, n_done = time.time(), 0
    while step < total:
        rng = np.random.default_rng([config.seed, step])
        torch.manual_seed(config.seed * 1_000_003 + step)   # Swin drop-path: resume-exact randomness
        idx, n_anchor, has_pair = _pick(samples, rng, options.batch_size)
        for g in optim.param_groups:
            g["lr"] = _lr_at(step, total, options)
        loss, stats = compute_losses(model, samples, idx, n_anchor, has_pair, rules, rng, options)
        if xs is not None:
            x_loss, x_stats = explanation_step(model, xs, config.seed, step, options.batch_size)
            loss = loss + x_loss
            stats.update(x_stats, total=stats["total"] + float(x_loss.detach()))
        if not math.isfinite(stats["total"]):
            raise MdnexError(out, f"loss became {stats['total']} at step {step}")
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, options.grad_clip)
        optim.step()
        step += 1
        n_done += 1
        history.append({"step": step, **{k: round(v, 6) for k, v in stats.items()}})
        if step % options.log_every == 0 or step == total:
            rate = n_done / max(time.time() - t_start, 1e-9)
            log(f"step {step}/{total} loss {stats['total']:.4f} act {stats['act']:.4f} smooth {stats['smooth']:.4f} "
                f"coll {stats['coll']:.4f} expl {stats['explain']:.3f} mon {stats['monitor']:.3f} ({rate:.2f} steps/s)")
        if step % options.save_every == 0 and step < total:
            _save_state(out, model, optim, step, {**meta, "history": history})
    meta.update({"history": history, "steps": step,
                 "final": history[-1] if history else None,
                 "train_steps_per_s": n_done / max(time.time() - t_start, 1e-9) if n_done else None})
    _save_state(out, model, optim, step, meta)
    side = save_checkpoint(out, model, meta)

    draw_loss_curve(history, curve_path(out))
    result = json.loads(side.with_suffix(".json").read_text())
    if dirs is not None:
        replace_dir(*dirs)
    return result
