"""Training samples for XYZ-Drive, read through the dataset reader API.

One sample per query frame (a frame with a camera image, or every frame of an episode
without camera). Each carries the model inputs, the expert label, the next query frame of
the same episode (for the smoothness term), the agents' future discs in the ego frame
(for the collision term) and an explanation target.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.format.bev import decode_bev, pack_layers, unpack_layers
from mdnex.io.torch_dataset import XYZ_MAX_REDUCTION, decode_camera
from mdnex.metrics.config import MetricConfig
from mdnex.metrics.explain import AUTO_RATIONALE, executed_maneuvers
from mdnex.sim.observation import GOAL_FIELDS
from mdnex.train.augment import load_geometry, perturb
from mdnex.train.navigation import NavigationInputs, navigation_inputs, redraw_route_bit

N_OBSTACLES = 6
"""Nearest agents kept per sample for the collision term (3 discs each)."""
PAIR_MAX_GAP = 5
"""Consecutive query frames further apart than this (frames, 0.5 s) form no smoothness pair."""


@dataclass(frozen=True)
class SampleSpec:
    """What to extract: camera size [px], horizon [steps], frame stride. BEV crops are the stored
    0.1 m/px ones; the model derives other map resolutions from them (see MapEncoder)."""

    image_px: int = 224
    horizon_steps: int = 20
    frame_stride: int = 1
    auto_rationales: bool = True
    recovery: bool = True          # keep region rasters for perturbed recovery samples (train.augment)
    navigation: MetricConfig | None = None
    """Rules whose navigation route replaces the stored (logged) route inputs: the next waypoint and
    the BEV route layer, as the closed loop gives them (:mod:`mdnex.train.navigation`); None = stored."""

    def __post_init__(self) -> None:
        if self.image_px < 16 or self.horizon_steps < 1 or self.frame_stride < 1:
            raise ValueError("SampleSpec: sizes, horizon and stride must be positive")


class SampleSet:
    """All samples of a set of episodes, held in memory as compact arrays (uint8 images, packed BEV)."""

    def __init__(self, arrays: dict[str, np.ndarray], texts: list[str], has_reference: np.ndarray,
                 episode_ids: list[str], spec: SampleSpec, geometry: list | None = None):
        self.a = arrays
        self.geometry = geometry or [None] * len(episode_ids)
        self.texts = texts
        self.has_reference = has_reference
        self.episode_ids = episode_ids
        self.spec = spec

    def __len__(self) -> int:
        return len(self.a["action"])

    def batch(self, idx: np.ndarray, device: str = "cpu", shift: np.ndarray | None = None,
              max_steer_rad: float = 0.6) -> dict:
        """Tensors for samples ``idx``: camera (B,3,S,S) [0,1], bev (B,C,256,256) {0,1}, goal, ego, action,
        obstacles (B,T,K,3) x, y, radius [m] in the ego frame, vehicle (B,4), plus numpy bev_full.

        ``shift`` (B, 2), (B, 3) or (B, 4): per-sample (dy [m], dyaw [rad]) recovery perturbation (0 =
        as logged), optionally a factor on the ego speed input (1 = as logged) and an offset added to it
        [m/s] (0 = as logged; the sum clipped at 0). The speed label is kept, so the model learns to
        return to the expert's speed, also from a creep where the expert stands still. Samples of episodes
        without a region raster keep their logged pose.
        """
        a = self.a
        ego = a["ego"][idx]
        if shift is not None and shift.shape[1] > 2:
            ego = ego.copy()
            ego[:, 0] *= shift[:, 2].astype(np.float32)
            if shift.shape[1] > 3:
                ego[:, 0] = np.maximum(ego[:, 0] + shift[:, 3].astype(np.float32), 0.0)
            shift = shift[:, :2]
        words = a["bev_words"][idx]
        goal = a["goal"][idx]
        action = a["action"][idx]
        obstacles = a["obstacles"][idx]
        if shift is not None and np.any(shift != 0):
            words, goal, action = words.copy(), goal.copy(), action.copy()
            # agents into the shifted ego frame: p' = R(-dyaw) (p - (0, dy))
            c, s = np.cos(shift[:, 1])[:, None, None], np.sin(shift[:, 1])[:, None, None]
            ox, oy = obstacles[..., 0], obstacles[..., 1] - shift[:, 0, None, None]
            obstacles = obstacles.copy()
            obstacles[..., 0], obstacles[..., 1] = c * ox + s * oy, -s * ox + c * oy
            for b in np.nonzero(np.any(shift != 0, axis=1))[0]:
                i = idx[b]
                g = self.geometry[a["episode"][i]]
                if g is None:
                    continue
                words[b], goal[b], action[b, 0] = perturb(g, int(a["frame_index"][i]), float(shift[b, 0]),
                                                          float(shift[b, 1]), float(a["ego"][i, 0]),
                                                          float(action[b, 0]), max_steer_rad)
        bev_full = unpack_layers_batch(words)
        out = {
            "camera": torch.from_numpy(a["camera"][idx].astype(np.float32) / 255.0).to(device),
            "bev": torch.from_numpy(bev_full).to(device).float(),  # uint8 to the device (4x fewer bytes), cast there
            "goal": torch.from_numpy(goal).to(device),
            "ego": torch.from_numpy(np.ascontiguousarray(ego)).to(device),
            "action": torch.from_numpy(action).to(device),
            "obstacles": torch.from_numpy(np.ascontiguousarray(obstacles, dtype=np.float32)).to(device),
            "vehicle": torch.from_numpy(a["vehicle"][idx]).to(device),
            "bev_full": bev_full,
        }
        return out


def unpack_layers_batch(words: np.ndarray) -> np.ndarray:
    """(B, H, W) uint16 -> (B, C, H, W) uint8 {0, 1}, C = len(BEV_LAYERS); crop by crop into one array."""
    n = len(C.BEV_LAYERS)
    if not len(words):
        return np.zeros((0, n, 1, 1), np.uint8)
    out = np.empty((len(words), n) + words.shape[1:], np.uint8)
    for b in range(len(words)):  # one packed crop at a time stays in cache while it is unpacked
        unpack_layers(words[b], n, out=out[b])
    return out


def _explanation_targets(ep, frame_idx: np.ndarray, fr, auto: bool) -> tuple[list[str], np.ndarray]:
    texts = [""] * len(frame_idx)
    has = np.zeros(len(frame_idx), bool)
    ex = ep.explanations()
    for row in ex.itertuples(index=False):
        sel = (frame_idx >= row.start_frame) & (frame_idx <= row.end_frame)
        text = " ".join(str(t) for t in (row.action, row.justification) if isinstance(t, str) and t).strip()
        for i in np.nonzero(sel)[0]:
            if text:
                texts[i] = text
                has[i] = True
    if auto:
        done = executed_maneuvers(fr["speed_mps"].to_numpy(float), fr["yaw_rad"].to_numpy(float))
        for i, f in enumerate(frame_idx):
            if not has[i]:
                texts[i] = AUTO_RATIONALE[done[f]]
    return texts, has


def _agent_discs(agents, frames, frame_idx: np.ndarray, horizon: int) -> np.ndarray:
    """(Q, T, K*3, 3) future agent discs (x, y, r) in the ego frame at each query frame; padding r = 0 at 1e3 m."""
    q = len(frame_idx)
    out = np.zeros((q, horizon, N_OBSTACLES * 3, 3), np.float32)
    out[..., :2] = 1e3
    if agents is None or len(agents) == 0:
        return out
    ag = agents[agents["valid"].astype(bool)]
    if len(ag) == 0:
        return out
    n = len(frames)
    tracks, tix = np.unique(ag["track_id"].to_numpy(), return_inverse=True)
    dense = np.full((len(tracks), n, 5), np.nan)
    fi = ag["frame_index"].to_numpy().astype(int)
    ok = (fi >= 0) & (fi < n)
    dense[tix[ok], fi[ok]] = ag[["x_m", "y_m", "yaw_rad", "length_m", "width_m"]].to_numpy(float)[ok]
    ex, ey, eyaw = (frames[c].to_numpy(float) for c in ("x_m", "y_m", "yaw_rad"))
    steps = np.arange(1, horizon + 1)
    for qi, f in enumerate(frame_idx):
        fut = dense[:, np.minimum(f + steps, n - 1)].copy()          # (A, T, 5)
        fut[:, f + steps > n - 1] = np.nan                           # no agent knowledge past the log end
        c, s = np.cos(eyaw[f]), np.sin(eyaw[f])
        dx, dy = fut[..., 0] - ex[f], fut[..., 1] - ey[f]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        lyaw = fut[..., 2] - eyaw[f]
        dist = np.where(np.isnan(lx), np.inf, np.hypot(lx, ly)).min(1)
        order = np.argsort(dist)[:N_OBSTACLES]
        order = order[np.isfinite(dist[order]) & (dist[order] < 60.0)]
        for k, a in enumerate(order):
            L, W = fut[a, :, 3], fut[a, :, 4]
            r = np.sqrt((L / 6) ** 2 + (W / 2) ** 2)
            for j, off in enumerate((-L / 3, 0 * L, L / 3)):
                px = lx[a] + np.cos(lyaw[a]) * off
                py = ly[a] + np.sin(lyaw[a]) * off
                valid = ~np.isnan(px)
                slot = k * 3 + j
                out[qi, valid, slot, 0] = px[valid]
                out[qi, valid, slot, 1] = py[valid]
                out[qi, valid, slot, 2] = r[valid]
    return out


def episode_samples(ep, spec: SampleSpec) -> tuple[dict[str, np.ndarray], list[str], np.ndarray,
                                                   NavigationInputs | None]:
    """Arrays of one episode's query frames (see :class:`SampleSet`), their explanation targets and
    reference flags, and the navigation inputs when ``spec.navigation`` asks for them."""
    where = f"episode {ep.episode_id}"
    fr = ep.frames()
    n = len(fr)
    if n < 2:
        raise MdnexError(where, "needs at least 2 frames")
    has_img = fr["has_image"].fillna(False).to_numpy(bool)
    q = np.nonzero(has_img)[0] if has_img.any() else np.arange(n)
    q = q[::spec.frame_stride]
    cols = ["steer_rad", "speed_norm"] + list(GOAL_FIELDS) + ["speed_mps", "accel_mps2", "yaw_rate_radps"]
    vals = fr[cols].to_numpy(np.float64)
    bad = ~np.isfinite(vals[q]).all(1)
    if bad.any():
        raise MdnexError(where, f"frame {int(q[np.argmax(bad)])} has a NaN label or input")
    prev_steer = np.concatenate([[0.0], fr["steer_rad"].to_numpy(float)[:-1]])
    arrays = {
        "action": fr[["steer_rad", "speed_norm"]].to_numpy(np.float32)[q],
        "goal": fr[list(GOAL_FIELDS)].to_numpy(np.float32)[q],
        "ego": np.c_[fr[["speed_mps", "accel_mps2", "yaw_rate_radps"]].to_numpy(np.float32), prev_steer][q]
        .astype(np.float32),
        "frame_index": q.astype(np.int32),
    }
    jpeg = ep.camera_jpeg(q) if has_img.any() else {}
    cam = np.zeros((len(q), 3, spec.image_px, spec.image_px), np.uint8)
    for i, f in enumerate(q):
        if int(f) in jpeg:
            try:
                cam[i] = np.round(decode_camera(jpeg[int(f)], spec.image_px, XYZ_MAX_REDUCTION) * 255
                                  ).astype(np.uint8)
            except cv2.error:
                raise MdnexError(where, f"camera JPEG of frame {int(f)} does not decode") from None
    arrays["camera"] = cam
    idx, blobs = ep.bev_blobs(q)
    by_frame = dict(zip(idx.tolist(), blobs))
    words = np.zeros((len(q), C.BEV_SIZE_PX, C.BEV_SIZE_PX), np.uint16)
    for i, f in enumerate(q):
        b = by_frame.get(int(f))
        if b is not None:
            try:
                words[i] = pack_layers(decode_bev(b))
            except ValueError as e:
                raise MdnexError(where, f"BEV crop of frame {int(f)}: {e}") from None
    nav = navigation_inputs(ep, fr, spec.navigation) if spec.navigation is not None else None
    if nav is not None:
        arrays["goal"] = nav.goal[q]
        x, y, yaw = (fr[c].to_numpy(float) for c in ("x_m", "y_m", "yaw_rad"))
        for i, f in enumerate(q):
            if int(f) in by_frame:
                redraw_route_bit(words[i], nav.route.xy, x[f], y[f], yaw[f])
    arrays["bev_words"] = words
    arrays["obstacles"] = _agent_discs(ep.agents(), fr, q, spec.horizon_steps)
    v = ep.vehicle
    arrays["vehicle"] = np.tile(np.array([[v.length_m, v.width_m, v.rear_axle_to_center_m, v.wheelbase_m]],
                                         np.float32), (len(q), 1))
    nxt = np.full(len(q), -1, np.int64)
    gap = np.diff(q)
    nxt[:-1] = np.where(gap <= PAIR_MAX_GAP, np.arange(1, len(q)), -1)
    arrays["next_local"] = nxt
    texts, has = _explanation_targets(ep, q, fr, spec.auto_rationales)
    return arrays, texts, has, nav


def select_episodes(ds, split: str | None, fraction: float, seed: int) -> list[str]:
    """Episode ids of ``split`` (all when the split is empty or None); with ``fraction`` < 1, the episodes
    of a deterministic ``fraction`` of its logs (``log_id``): windows of one log overlap in time, so
    subsampling windows would still show nearly every log."""
    ids = ds.episode_ids(split) if split else ds.episode_ids()
    if split and not ids:
        raise MdnexError(ds.root, f"no episodes in split {split!r} (run mdnex split first or pass --split all)")
    ids = sorted(ids)
    if fraction < 1.0:
        log_of = ds.episodes.set_index("episode_id").loc[ids, "log_id"].astype(str)
        logs = sorted(set(log_of))
        k = max(1, int(round(fraction * len(logs))))
        keep = set(np.random.default_rng(seed).choice(logs, size=k, replace=False).tolist())
        ids = [e for e in ids if log_of[e] in keep]
    return ids


def build_samples(ds, episode_ids: list[str], spec: SampleSpec, progress=None) -> SampleSet:
    """Concatenate the samples of ``episode_ids``; next-frame links become global indices."""
    chunks, texts, has, eps, geoms = [], [], [], [], []
    base = 0
    for eid in episode_ids:
        ep = ds.episode(eid)
        arrays, t, h, nav = episode_samples(ep, spec)
        if spec.recovery:
            geoms.append(load_geometry(ep, ep.frames(), nav))
        else:
            geoms.append(None)
        nl = arrays.pop("next_local")
        arrays["next"] = np.where(nl >= 0, nl + base, -1)
        arrays["episode"] = np.full(len(nl), len(eps), np.int32)
        base += len(nl)
        chunks.append(arrays)
        texts += t
        has.append(h)
        eps.append(eid)
        if progress is not None:
            progress(eid, len(nl))
    if not chunks:
        raise MdnexError(getattr(ds, "root", "dataset"), "no training samples")
    keys = chunks[0].keys()
    merged = {k: np.concatenate([c[k] for c in chunks]) for k in keys}
    return SampleSet(merged, texts, np.concatenate(has), eps, spec, geoms)
