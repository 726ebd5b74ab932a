"""``xyz-drive``: the XYZ-Drive model as an mdnex model plugin (default: the shipped tiny checkpoint)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from mdnex.errors import MdnexError
from mdnex.format.records import VehicleSpec
from mdnex.io.torch_dataset import XYZ_MAX_REDUCTION, decode_camera
from mdnex.io.training_lineage import LINEAGE_KEYS
from mdnex.metrics.rules import load_rules
from mdnex.models.xyz_drive import DEFAULT_CHECKPOINT
from mdnex.models.xyz_drive import info as model_info
from mdnex.models.xyz_drive.checkpoint import load_checkpoint
from mdnex.models.xyz_drive.monitor import override_actions
from mdnex.plugin import EpisodeInfo, ModelPlugin
from mdnex.sim.observation import Actions, Observations

STANDSTILL_MPS = 0.0
"""Speed commands below this [m/s] are sent as 0 (``standstill_mps``; 0, the default, turns the hold off).
A learned speed head can regress a small positive speed where the expert stands still and, in closed
loop, read its own creep back as ego speed and accelerate; CARLA imitation agents' controllers (LBC,
TransFuser) brake below 0.4 m/s for that reason. The shipped checkpoint learns to stop from a creep
instead (``TrainOptions.speed_recovery_offset_mps``), and on the val split the hold adds nothing to it
(docs/model.md "Standstill hold")."""

OVERRIDE_TEXT = {
    "steer": "the safety monitor steers away from the road edge",
    "slow": "the safety monitor slows down before the road edge",
    "brake": "the safety monitor stops the car because contact is imminent",
}


class XYZDrivePlugin(ModelPlugin):
    """Goal-centred cross-attention VLM planner (arXiv 2507.23064) with explanations and a collision monitor."""

    name = "xyz-drive"
    description = "XYZ-Drive: goal-centred cross-attention of camera, BEV map and waypoint into an Mllama backbone"
    inputs = frozenset({"camera", "bev", "goal", "ego"})

    def __init__(self, checkpoint: str | None = None, monitor: bool = True, explain: bool = True,
                 device: str = "cpu", threads: int | None = 1, p_contact: float = 0.5,
                 min_confidence: float = 0.8, standstill_mps: float = STANDSTILL_MPS, explain_every: int = 1,
                 **_: Any) -> None:
        super().__init__(monitor=monitor, explain=explain, p_contact=p_contact, min_confidence=min_confidence,
                         standstill_mps=standstill_mps, explain_every=explain_every)
        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if path.is_dir():  # a checkpoint folder written by mdnex train --out DIR
            path = path / "model.safetensors"
        if not path.exists():
            raise MdnexError(path, "XYZ-Drive checkpoint not found (train one with mdnex train)")
        if threads:
            # the tiny model's ops are too small to gain from intra-op threads, and on a busy
            # CPU spinning thread pools make a query 10x slower (measured: 1.6 s vs 0.13 s)
            torch.set_num_threads(int(threads))
        self.model, self.sidecar, _ = load_checkpoint(path, device=device)
        self.model.eval()
        self._checkpoint = str(path)
        self.device = device
        self.monitor, self.explain = bool(monitor), bool(explain)
        self.p_contact, self.min_confidence = float(p_contact), float(min_confidence)
        self.standstill_mps = float(standstill_mps)
        if not self.standstill_mps >= 0.0:
            raise MdnexError(self.name, f"standstill_mps must be >= 0, got {standstill_mps!r}")
        if int(explain_every) < 1:
            raise MdnexError(self.name, f"explain_every must be >= 1, got {explain_every!r}")
        self.explain_every = int(explain_every)
        self._queries: dict[str, int] = {}
        self._last_text: dict[str, str | None] = {}
        self._episodes: dict[str, EpisodeInfo] = {}
        self._rollout = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, **config: Any) -> XYZDrivePlugin:
        return cls(checkpoint=str(path), **config)

    def training_lineage(self) -> dict | None:
        """The checkpoint sidecar's record of its training data (None keys for old checkpoints)."""
        return {k: self.sidecar.get(k) for k in LINEAGE_KEYS}

    @classmethod
    def info(cls, config: str | None = None) -> dict:
        out = super().info(config)
        out["parameters"] = model_info(config or "tiny")
        return out

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for ep in episodes:
            self._episodes[ep.episode_id] = ep
            self._queries.pop(ep.episode_id, None)
            self._last_text.pop(ep.episode_id, None)
            if self._rollout is None and getattr(ep, "rules", None) is not None:
                self._rollout = ep.rules.rollout

    def _camera(self, jpegs, n: int) -> np.ndarray:
        px = self.model.config.vision.image_px
        out = np.zeros((n, 3, px, px), np.float32)
        if jpegs is None:
            return out

        for i, j in enumerate(jpegs):
            if j is not None:
                try:
                    out[i] = decode_camera(j, px, XYZ_MAX_REDUCTION)
                except cv2.error:
                    pass  # an undecodable frame is seen as a black image, like a missing one
        return out

    def act(self, observations: Observations) -> Actions:
        obs = observations
        n = len(obs)
        if n == 0:
            return Actions(np.zeros(0), np.zeros(0))
        for name in ("bev", "goal", "ego"):
            if getattr(obs, name) is None:
                raise MdnexError(self.name, f"observations lack {name!r}")
        goal = np.nan_to_num(np.asarray(obs.goal, np.float32))
        ego = np.nan_to_num(np.asarray(obs.ego, np.float32))
        bev = np.asarray(obs.bev, np.uint8)
        batch = {"camera": torch.from_numpy(self._camera(obs.camera_jpeg, n)),
                 "bev": torch.from_numpy(bev.astype(np.float32)),
                 "goal": torch.from_numpy(goal), "ego": torch.from_numpy(ego)}
        batch = {k: v.to(self.device) for k, v in batch.items()}
        with torch.no_grad():
            out, texts = self._forward(batch, obs.episode_ids)
        steer = out["steer_rad"].double().cpu().numpy()
        speed = out["speed_norm"].double().cpu().numpy()
        conf = torch.sigmoid(out["conf_logit"]).double().cpu().numpy()
        if self.monitor:
            steer, speed, texts = self._override(obs, bev, ego, steer, speed, conf, texts)
        speed = self._hold_standstill(speed)
        return Actions(steer_rad=steer, speed_norm=speed, explanation=tuple(texts), confidence=conf)

    def _forward(self, batch: dict, episode_ids) -> tuple[dict, list]:
        """Model outputs for the batch and an explanation per row: a new one every ``explain_every``-th query
        of an episode, the episode's last one in between (the actions do not depend on the text)."""
        n = len(episode_ids)
        if not self.explain:
            return self.model(batch), [None] * n
        if self.explain_every == 1:
            return self.model.generate(batch)
        due = np.array([self._queries.get(e, 0) % self.explain_every == 0 for e in episode_ids])
        for e in episode_ids:
            self._queries[e] = self._queries.get(e, 0) + 1
        out = self.model(batch)
        if due.any():
            rows = torch.from_numpy(np.nonzero(due)[0]).to(self.device)
            _, new = self.model.generate({k: v.index_select(0, rows) for k, v in batch.items()})
            self._last_text.update(zip((e for e, d in zip(episode_ids, due) if d), new))
        return out, [self._last_text.get(e) for e in episode_ids]

    def _hold_standstill(self, speed_norm: np.ndarray) -> np.ndarray:
        """Speed commands under ``standstill_mps`` become 0: the controller holds the car instead of creeping."""
        if self.standstill_mps <= 0.0:
            return speed_norm
        v_max = (self._rollout or load_rules().rollout).v_max_mps
        return np.where(speed_norm * v_max < self.standstill_mps, 0.0, speed_norm)

    def _override(self, obs, bev, ego, steer, speed, conf, texts):
        rollout = self._rollout or load_rules().rollout
        geo, wb = [], []
        for eid in obs.episode_ids:
            info = self._episodes.get(eid)
            v = info.vehicle if info is not None else VehicleSpec()
            geo.append((v.length_m, v.width_m, v.rear_axle_to_center_m))
            wb.append(v.wheelbase_m)
        s2, u2, _, kind = override_actions(self.model.monitor, bev, ego[:, 0].astype(np.float64), steer, speed,
                                           conf, np.array(geo), np.array(wb), rollout, self.p_contact,
                                           self.min_confidence)
        texts = [OVERRIDE_TEXT.get(k, t) for k, t in zip(kind, texts)]
        return s2, u2, texts
