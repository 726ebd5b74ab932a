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
from mdnex.io.atomic import AtomicFile, write_bytes_atomic
from mdnex.models.xyz_drive.config import XYZDriveConfig

FORMAT = "xyz-drive-checkpoint/1"


def sidecar_path(path: str | os.PathLike) -> Path:
    return Path(path).with_suffix(".json")


def save_checkpoint(path: str | os.PathLike, model, meta: dict | None = None,
                    extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write the weights and the sidecar JSON, each atomically (``.tmp`` + rename). Returns the path."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for k, v in (extra_tensors or {}).items():
        tensors[k] = v.detach().cpu().contiguous()
    vocab = getattr(model.tokenizer, "vocab", None)
    side = {"format": FORMAT, "config": model.config.to_dict(), "vocab": vocab, **(meta or {})}
    header = {"format": FORMAT, "config": model.config.to_json()}
    with AtomicFile(path, path.with_name(path.name + ".tmp")) as tmp:
        save_file(tensors, str(tmp), metadata=header)
    side_path = sidecar_path(path)
    write_bytes_atomic(side_path, json.dumps(side, indent=1, sort_keys=True, default=str).encode(), fsync=False,
                       tmp=side_path.with_name(side_path.name + ".tmp"))
    return path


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
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from mdnex.models.xyz_drive import build_model

    path = Path(path)
    if not path.is_file():
        raise MdnexError(path, "checkpoint not found")
    side = read_sidecar(path)
    try:
        config = XYZDriveConfig.from_dict(side["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise MdnexError(sidecar_path(path), f"invalid config ({e})") from None
    model = build_model(config, vocab=side.get("vocab"))
    try:
        tensors = load_file(str(path), device=device)
    except (SafetensorError, OSError) as e:
        raise MdnexError(path, f"unreadable safetensors file ({e})") from None
    own = {k: v for k, v in tensors.items() if not k.startswith("_train.")}
    missing, unexpected = model.load_state_dict(own, strict=False)
    if missing or unexpected:
        raise MdnexError(path, f"weights do not match the config ({len(missing)} missing, "
                               f"{len(unexpected)} unexpected, e.g. {(missing or unexpected)[0]})")
    for k, v in own.items():
        if not torch.isfinite(v).all():
            raise MdnexError(path, f"tensor {k} holds NaN or inf")
    model.to(device)
    return model, side, {k[7:]: v for k, v in tensors.items() if k.startswith("_train.")}
