"""Semantic cues from the front camera: PhysNav-DG's semantic branch, a small learned camera model.

The PhysNav-DG paper has a vision-language model supply semantic cues to its planner. Here a
small CNN (:class:`CueNet`) predicts from one front-camera image the cues the planner acts on
(:data:`CUE_FIELDS`): the state of the traffic light ahead (none / red / yellow) and the distance
to its stop line, a vehicle in the path ahead and its gap, a vulnerable road user (pedestrian,
cyclist) in the path and its gap. The rationale is a template filled from the cues
(:func:`cue_rationale`). Trained with ``mdnex train --model physnav-dg`` (:mod:`mdnex.train.cues`),
shipped as ``checkpoints/physnav-cues.safetensors`` with a sidecar giving its training lineage.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from mdnex.errors import MdnexError
from mdnex.io.torch_dataset import decode_image
from mdnex.models.weights import load_state, load_weights, save_weights, sidecar_path

DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "physnav-cues.safetensors"
FORMAT = "mdnex-cues-checkpoint/1"
LIGHT_CLASSES = ("none", "red", "yellow")
"""Light-ahead classes: red includes flashing red, yellow flashing yellow; green and unknown are none."""
CUE_FIELDS = ("light", "light_distance_m", "vehicle_in_path", "vehicle_gap_m", "vru_in_path", "vru_gap_m")
"""What :class:`CueNet` predicts per image; distances from the front bumper along the route [m]."""
CUE_RANGE_M = 40.0
"""Cues are labelled (and predicted) up to this distance ahead of the front bumper [m]."""


@dataclass(frozen=True)
class CueConfig:
    """Input size [px] and channel widths of :class:`CueNet`."""

    width_px: int = 320
    height_px: int = 192
    channels: tuple[int, ...] = (16, 32, 48, 64)

    def __post_init__(self) -> None:
        if self.width_px < 32 or self.height_px < 32 or not self.channels:
            raise ValueError("CueConfig: the image must be >= 32 px each way and there must be channels")


def cue_image(jpeg: bytes | None, cfg: CueConfig) -> np.ndarray:
    """(3, H, W) uint8 RGB camera input from JPEG bytes (DCT-reduced decode, at most 1/4); zeros without an image."""
    if jpeg is None:
        return np.zeros((3, cfg.height_px, cfg.width_px), np.uint8)
    try:  # at most 1/4: the shipped cue model was trained on 1/4-scale decodes
        img = decode_image(jpeg, cfg.height_px, cfg.width_px, max_reduction=4)
    except cv2.error:
        return np.zeros((3, cfg.height_px, cfg.width_px), np.uint8)
    return np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1))


class CueNet(nn.Module):
    """Strided conv encoder, max and mean pooled, into the cue heads.

    forward: (B, 3, H, W) uint8 -> (B, 8) float: 3 light logits, vehicle and VRU logits, and the three
    distances as fractions of :data:`CUE_RANGE_M` (sigmoid)."""

    def __init__(self, cfg: CueConfig = CueConfig()):
        super().__init__()
        self.cfg = cfg
        layers, c_in = [], 3
        for i, c in enumerate(cfg.channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            c_in = c
        layers += [nn.Conv2d(c_in, c_in, 3, padding=1), nn.ReLU(inplace=True)]
        self.encoder = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(2 * c_in, 64), nn.ReLU(inplace=True), nn.Linear(64, 8))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.float() / 255.0 - 0.5
        f = self.encoder(x)
        pooled = torch.cat([f.amax(dim=(2, 3)), f.mean(dim=(2, 3))], dim=1)
        out = self.head(pooled)
        return torch.cat([out[:, :5], torch.sigmoid(out[:, 5:])], dim=1)


@dataclass(frozen=True)
class Cues:
    """Decoded cues of B images: probabilities and distances [m] from the front bumper, all (B,)."""

    p_red: np.ndarray
    p_yellow: np.ndarray
    light_distance_m: np.ndarray
    p_vehicle: np.ndarray
    vehicle_gap_m: np.ndarray
    p_vru: np.ndarray
    vru_gap_m: np.ndarray

    @classmethod
    def from_output(cls, out: torch.Tensor) -> Cues:
        o = out.detach().cpu().numpy().astype(np.float64)
        light = torch.softmax(out[:, :3].detach(), dim=1).cpu().numpy().astype(np.float64)
        sig = 1.0 / (1.0 + np.exp(-o[:, 3:5]))
        return cls(p_red=light[:, 1], p_yellow=light[:, 2], light_distance_m=o[:, 5] * CUE_RANGE_M,
                   p_vehicle=sig[:, 0], vehicle_gap_m=o[:, 6] * CUE_RANGE_M,
                   p_vru=sig[:, 1], vru_gap_m=o[:, 7] * CUE_RANGE_M)


def cue_rationale(cause: str | None, stopping: bool) -> str | None:
    """The templated rationale of a cue-driven manoeuvre (None: no cue acted)."""
    if cause is None:
        return None
    what = {"red": "the light ahead is red", "yellow": "the light ahead is turning red",
            "vru": "a pedestrian is in its path", "vehicle": "a vehicle ahead is close"}[cause]
    if cause == "vehicle" and stopping:
        what = "the vehicle ahead has stopped"
    return f"The car {'stops' if stopping else 'slows down'} because {what}."


def save_cue_checkpoint(path: str | Path, model: CueNet, meta: dict) -> Path:
    """Weights (safetensors) and the JSON sidecar (format, config, lineage, recipe), each atomically."""
    side = {"format": FORMAT, "config": asdict(model.cfg), **meta}
    return save_weights(path, model.state_dict(), {"format": FORMAT}, side)


def load_cue_checkpoint(path: str | Path) -> tuple[CueNet, dict]:
    """(model in eval mode, sidecar) of a cue checkpoint; one-line errors name the file."""
    path = Path(path)
    sp = sidecar_path(path)
    if not path.is_file() or not sp.is_file():
        raise MdnexError(path, "cue checkpoint or its sidecar JSON not found (train one with mdnex train "
                               "--model physnav-dg)")
    try:
        side = json.loads(sp.read_text())
        cfg = side.get("config", {})
        cfg = CueConfig(**{**cfg, "channels": tuple(cfg.get("channels", CueConfig.channels))})
    except (ValueError, TypeError) as e:
        raise MdnexError(sp, f"unreadable cue checkpoint sidecar ({e})") from None
    if side.get("format") != FORMAT:
        raise MdnexError(sp, f"not a cue checkpoint (format {side.get('format')!r})")
    model = CueNet(cfg)
    load_state(model, load_weights(path), path)
    model.eval()
    return model, side
