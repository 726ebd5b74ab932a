"""Training of PhysNav-DG's semantic branch (:mod:`mdnex.models.cues`) on a dataset's train split.

Samples come from the closed-loop simulator driven by the logged expert's actions, so the
camera image of a synthetic episode is the one the evaluator renders (:mod:`mdnex.synth.render`),
and the labels come from the perception-given fields at the same state: the ``signals`` rows
(the nearest stop point on the route ahead and its state) and the ``agents`` rows projected onto
the navigation route (a road user whose centre lies within the corridor and ahead of the front
bumper). Labels are privileged; the model sees the camera image only.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.io.training_lineage import training_lineage
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.models.baselines.tracking import DenseRoute
from mdnex.models.cues import CUE_RANGE_M, LIGHT_CLASSES, CueConfig, CueNet, cue_image, save_cue_checkpoint
from mdnex.sim.contract import episode_info
from mdnex.sim.observation import AGENT_OBS_FIELDS, SIGNAL_OBS_FIELDS
from mdnex.sim.render import has_render_camera
from mdnex.synth.render import EpisodeRenderer
from mdnex.synth.scene import town_for
from mdnex.train.data import select_episodes

VEHICLE_CORRIDOR_M = 1.8
"""A vehicle is in the path when its centre lies within this lateral distance of the route [m]."""
VRU_CORRIDOR_M = 2.5
"""The same for pedestrians and cyclists, whose crossing paths start further out [m]."""
_VRU = {C.AGENT_CLASSES.index(c) for c in ("pedestrian", "cyclist") if c in C.AGENT_CLASSES}
_RED = {C.SIGNAL_STATES.index(s) for s in ("red", "flashing_red")}
_YELLOW = {C.SIGNAL_STATES.index(s) for s in ("yellow", "flashing_yellow")}
_A = {n: i for i, n in enumerate(AGENT_OBS_FIELDS)}
_SIG = {n: i for i, n in enumerate(SIGNAL_OBS_FIELDS)}


@dataclass(frozen=True)
class CueTrainOptions:
    """Sampling and optimisation settings of the cue model."""

    split: str = C.Split.TRAIN.value
    frame_stride: int = 1
    steps: int = 2500
    batch_size: int = 32
    lr: float = 2e-3
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.frame_stride < 1 or self.steps < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("CueTrainOptions: stride, steps, batch size and lr must be positive")


def cue_labels(pose: np.ndarray, agents: np.ndarray | None, signals: np.ndarray | None, route: DenseRoute,
               front_m: float, hint_station: float | None = None) -> tuple[np.ndarray, float]:
    """Labels (6,) float32 in ``CUE_FIELDS`` order (light class index, then distances [m] / flags; a
    distance is NaN where its cue is absent) of one state, and the ego's route station [m].

    ``pose`` (3,) rear axle; ``agents`` (A, 8) ``AGENT_OBS_FIELDS``; ``signals`` (S, 4) ``SIGNAL_OBS_FIELDS``."""
    out = np.array([0, np.nan, 0, np.nan, 0, np.nan], np.float32)
    st = route.project(float(pose[0]), float(pose[1]), hint_station)
    if signals is not None:
        for row in signals:
            d = float(row[_SIG["distance_m"]]) - front_m
            if not np.isfinite(d) or d < -1.0 or d > CUE_RANGE_M:
                continue
            code = int(row[_SIG["state_code"]])
            if code in _RED or code in _YELLOW:
                out[0], out[1] = (1 if code in _RED else 2), max(d, 0.0)
            break  # the nearest stop point ahead decides
    if agents is not None and len(agents):
        a = agents[np.isfinite(agents[:, 0])]
        if len(a):
            lo = int(np.searchsorted(route.station, st - 5.0))
            hi = int(np.searchsorted(route.station, st + CUE_RANGE_M + 15.0)) + 1
            rx, ry, ryaw, rs = route.x[lo:hi], route.y[lo:hi], route.yaw[lo:hi], route.station[lo:hi]
            d2 = (a[:, None, 0] - rx[None]) ** 2 + (a[:, None, 1] - ry[None]) ** 2
            j = np.argmin(d2, axis=1)
            lat = np.abs(-np.sin(ryaw[j]) * (a[:, 0] - rx[j]) + np.cos(ryaw[j]) * (a[:, 1] - ry[j]))
            gap = rs[j] - st - front_m - 0.5 * a[:, _A["length_m"]]
            ahead = (gap > -1.0) & (gap <= CUE_RANGE_M)
            vru = np.isin(a[:, _A["class_id"]].astype(int), list(_VRU))
            for flag, corridor, sel in ((2, VEHICLE_CORRIDOR_M, ~vru), (4, VRU_CORRIDOR_M, vru)):
                hit = ahead & sel & (lat <= corridor)
                if hit.any():
                    out[flag], out[flag + 1] = 1.0, max(float(gap[hit].min()), 0.0)
    return out, st


SIGNAL_STOP_LATERAL_M = 0.5
"""A synthetic signal's stop line governs the route when the route passes this close to the line [m]."""


def _crossing(route: DenseRoute, sx: np.ndarray, sy: np.ndarray) -> tuple[int, float]:
    """(route sample index, distance [m]) of the route sample nearest to the segment (sx, sy) (2,) each."""
    d = np.array([sx[1] - sx[0], sy[1] - sy[0]])
    t = np.clip(((route.x - sx[0]) * d[0] + (route.y - sy[0]) * d[1]) / max(float(d @ d), 1e-9), 0.0, 1.0)
    dist = np.hypot(route.x - (sx[0] + t * d[0]), route.y - (sy[0] + t * d[1]))
    k = int(np.argmin(dist))
    return k, float(dist[k])


class SyntheticLights:
    """The light governing the route ahead in a synthetic episode, from its render reference (the synth
    world's junctions and signal plans: logs without logged signal states still show lamps)."""

    def __init__(self, episode, route: DenseRoute):
        self.renderer = EpisodeRenderer(episode)
        ref = self.renderer.ref
        town = town_for(str(ref["location"]), int(ref["seed"]))
        stops = []
        for j in town.junctions:
            if j.control != "signal":
                continue
            for a in j.approaches:
                seg = np.asarray(a.stop_line, float)
                # the driving direction into the junction, town frame -> episode-local
                sx, sy, incoming = self.renderer.from_town(seg[:, 0], seg[:, 1],
                                                           np.arctan2(-a.out_dir[1], -a.out_dir[0]))
                k, gap = _crossing(route, sx, sy)
                if gap > SIGNAL_STOP_LATERAL_M or np.cos(float(incoming) - route.yaw[k]) < 0.7:
                    continue
                stops.append((float(route.station[k]), (j.id, a.index)))
        self.stops = sorted(stops)

    def signals(self, frame_index: int, station_m: float) -> np.ndarray:
        """(S, 4) ``SIGNAL_OBS_FIELDS``-like rows (distance from the rear axle along the route, NaN stop
        point, state code in ``constants.SIGNAL_STATES``) of the stop lines ahead."""
        states = self.renderer.signals(frame_index) if self.stops else {}
        code = {0: C.SIGNAL_STATES.index("red"), 1: C.SIGNAL_STATES.index("yellow"),
                2: C.SIGNAL_STATES.index("green")}
        rows = [(st - station_m, np.nan, np.nan, code.get(states.get(key, -1), 0))
                for st, key in self.stops if st - station_m > -5.0]
        return np.array(rows, np.float32).reshape(-1, 4)


def build_cue_samples(ds, episode_ids: list[str], cfg: CueConfig, stride: int, rules=None,
                      log: Callable[[str], None] | None = None, chunk: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(images (N, 3, H, W) uint8, labels (N, 6) float32) at every ``stride``-th query of the expert's
    closed-loop drive through each episode (camera episodes only)."""
    rules = rules or load_rules()
    eps = [ds.episode(e) for e in episode_ids]
    eps = [e for e in eps if bool(e.meta.get("has_camera"))]
    images, labels = [], []
    t0 = time.time()
    for c0 in range(0, len(eps), chunk):
        part = eps[c0:c0 + chunk]
        sim = BatchRollout(part, rules, frozenset({"pose", "camera", "agents", "signals"}),
                           camera_renderer=EpisodeRenderer)
        infos = [episode_info(ep, rules, False, sc.nav_route) for ep, sc in zip(part, sim.scenes)]
        routes = [DenseRoute.from_route(i.route) for i in infos]
        fronts = [i.vehicle.rear_axle_to_center_m + 0.5 * i.vehicle.length_m for i in infos]
        hints: list[float | None] = [None] * len(part)
        lights = [_synthetic_lights(ep, r) for ep, r in zip(part, routes)]
        while not sim.done:
            rows = sim.query_rows()
            if len(rows) and sim.t % stride == 0:
                obs = sim.observations(rows)
                for k, i in enumerate(rows):
                    sig = obs.signals[k]
                    if lights[i] is not None and not np.isfinite(sig[:, 0]).any():
                        st = routes[i].project(float(obs.pose[k, 0]), float(obs.pose[k, 1]), hints[i])
                        sig = lights[i].signals(sim.t, st)
                    lab, hints[i] = cue_labels(obs.pose[k], obs.agents[k], sig, routes[i], fronts[i], hints[i])
                    images.append(cue_image(obs.camera_jpeg[k], cfg))
                    labels.append(lab)
            sim.step(sim.expert_actions(rows) if len(rows) else None, rows)
        if log:
            log(f"cue samples: {min(c0 + chunk, len(eps))}/{len(eps)} episodes, {len(labels)} samples, "
                f"{time.time() - t0:.0f} s")
    if not labels:
        return np.zeros((0, 3, cfg.height_px, cfg.width_px), np.uint8), np.zeros((0, 6), np.float32)
    return np.stack(images), np.stack(labels)


def _synthetic_lights(episode, route: DenseRoute) -> SyntheticLights | None:
    if not has_render_camera(episode.meta):
        return None
    try:
        return SyntheticLights(episode, route)
    except MdnexError:
        return None


def _augment(x: torch.Tensor, rng: np.random.Generator, max_shift_px: int = 12) -> torch.Tensor:
    """Brightness jitter and a horizontal shift (edge-padded) of a (B, 3, H, W) uint8 batch; the labels
    (what lies in the path ahead) do not change with either."""
    if rng.random() < 0.5:
        x = (x.float() * float(rng.uniform(0.7, 1.3))).clamp(0, 255).to(torch.uint8)
    shift = int(rng.integers(-max_shift_px, max_shift_px + 1))
    if shift > 0:
        x = torch.cat([x[..., :1].expand(*x.shape[:3], shift), x[..., :-shift]], dim=3)
    elif shift < 0:
        x = torch.cat([x[..., -shift:], x[..., -1:].expand(*x.shape[:3], -shift)], dim=3)
    return x


def cue_loss(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Cross-entropy on the light class, BCE on the two in-path flags (positives weighted 3x), and
    smooth-L1 on each present cue's distance (as a fraction of :data:`CUE_RANGE_M`)."""
    light = y[:, 0].long()
    loss = F.cross_entropy(out[:, :3], light, weight=torch.tensor([1.0, 3.0, 3.0]))
    for j, flag in ((3, 2), (4, 4)):
        loss = loss + F.binary_cross_entropy_with_logits(out[:, j], y[:, flag], pos_weight=torch.tensor(3.0))
    for j, dist in ((5, 1), (6, 3), (7, 5)):
        m = torch.isfinite(y[:, dist])
        if m.any():
            loss = loss + F.smooth_l1_loss(out[m, j], y[m, dist] / CUE_RANGE_M, beta=0.05)
    return loss


def train_cues(ds, out: Path, options: CueTrainOptions = CueTrainOptions(), cfg: CueConfig = CueConfig(),
               command: str | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Build samples of ``options.split``, train :class:`CueNet`, write ``out`` (a .safetensors file) and
    its sidecar. Returns the sidecar dict."""
    torch.set_num_threads(int(options.threads))
    torch.manual_seed(options.seed)
    ids = select_episodes(ds, None if options.split == "all" else options.split, 1.0, options.seed)
    t0 = time.time()
    images, labels = build_cue_samples(ds, ids, cfg, options.frame_stride, log=log)
    t_samples = time.time() - t0
    if not len(labels):
        raise MdnexError(ds.root, f"no camera episodes in split {options.split!r} to train the cue model on")
    model = CueNet(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=options.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=options.lr, total_steps=options.steps, pct_start=0.1)
    x_all, y_all = torch.from_numpy(images), torch.from_numpy(labels)
    model.train()
    t1, losses = time.time(), []
    for step in range(options.steps):
        rng = np.random.default_rng([options.seed, step])
        idx = torch.from_numpy(rng.integers(0, len(labels), options.batch_size))
        x = _augment(x_all[idx], rng)
        loss = cue_loss(model(x), y_all[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if log and (step + 1) % 100 == 0:
            log(f"cue step {step + 1}/{options.steps} loss {np.mean(losses[-100:]):.4f}")
    t_train = time.time() - t1
    model.eval()
    counts = {"samples": int(len(labels)),
              **{f"light_{c}": int((labels[:, 0] == k).sum()) for k, c in enumerate(LIGHT_CLASSES)},
              "vehicle_in_path": int(labels[:, 2].sum()), "vru_in_path": int(labels[:, 4].sum())}
    meta = {"lineage": training_lineage(ds, ids), "options": asdict(options), "label_counts": counts,
            "command": command, "sample_wall_s": round(t_samples, 1), "train_wall_s": round(t_train, 1),
            "steps_per_s": round(options.steps / max(t_train, 1e-9), 3),
            "final_loss": float(np.mean(losses[-100:]))}
    save_cue_checkpoint(out, model, meta)
    return meta
