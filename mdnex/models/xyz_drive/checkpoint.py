"""Safetensors checkpoints of XYZ-Drive: weights + a JSON sidecar (config, vocabulary, data, command).

``<name>.safetensors`` holds every tensor (the frozen ones too, so a checkpoint is self-contained);
its metadata and ``<name>.json`` both carry the config JSON, the tokenizer vocabulary,
the training data fingerprint and the command that produced it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from mdnex.errors import MdnexError
from mdnex.models.weights import load_state, load_weights, save_weights, sidecar_path
from mdnex.models.xyz_drive import build_model
from mdnex.models.xyz_drive.config import XYZDriveConfig

FORMAT = "xyz-drive-checkpoint/1"


def save_checkpoint(path: str | os.PathLike, model, meta: dict | None = None,
                    extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write the weights (``extra_tensors`` beside the model's) and the sidecar JSON, each atomically
    (:func:`mdnex.models.weights.save_weights`). Returns the path."""
    vocab = getattr(model.tokenizer, "vocab", None)
    side = {"format": FORMAT, "config": model.config.to_dict(), "vocab": vocab, **(meta or {})}
    header = {"format": FORMAT, "config": model.config.to_json()}
    return save_weights(path, {**model.state_dict(), **(extra_tensors or {})}, header, side)


def read_sidecar(path: str | os.PathLike) -> dict:
    p = sidecar_path(path)
    if not p.exists():
        raise MdnexError(p, "checkpoint sidecar JSON missing (config and vocabulary are stored there)")
    try:
        side = json.loads(p.read_text())
    except ValueError as e:
        raise MdnexError(p, f"unreadable checkpoint sidecar ({e})") from None
    if side.get("format") != FORMAT:
        raise MdnexError(p, f"not an XYZ-Drive checkpoint (format {side.get('format')!r})")
    return side


def load_checkpoint(path: str | os.PathLike, device: str = "cpu"):
    """Build the model described by the sidecar and load the weights.

    Returns (model, sidecar dict, training tensors): the last holds a resume state's
    ``_train.*`` tensors with the prefix removed (empty for a plain checkpoint)."""
    path = Path(path)
    if not path.is_file():
        raise MdnexError(path, "checkpoint not found")
    side = read_sidecar(path)
    try:
        config = XYZDriveConfig.from_dict(side["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise MdnexError(sidecar_path(path), f"invalid config ({e})") from None
    model = build_model(config, vocab=side.get("vocab"))
    tensors = load_weights(path, device)
    load_state(model, {k: v for k, v in tensors.items() if not k.startswith("_train.")}, path)
    model.to(device)
    return model, side, {k[7:]: v for k, v in tensors.items() if k.startswith("_train.")}
