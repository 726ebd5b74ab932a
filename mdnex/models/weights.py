"""Checkpoint files of mdnex's learned models: safetensors weights and a JSON sidecar beside them.

``<name>.safetensors`` holds the tensors, ``<name>.json`` what rebuilds the model (format,
config, lineage). Each file is written atomically (``<name>.tmp`` + rename), without fsync:
a checkpoint is rewritten by the next save, never appended to.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch

from mdnex.errors import MdnexError
from mdnex.io.atomic import AtomicFile, write_bytes_atomic


def sidecar_path(path: str | os.PathLike) -> Path:
    """The sidecar JSON beside the weights file ``path``."""
    return Path(path).with_suffix(".json")


def save_weights(path: str | os.PathLike, tensors: Mapping[str, torch.Tensor], metadata: dict[str, str],
                 sidecar: dict) -> Path:
    """Write ``tensors`` (detached, on CPU) with the safetensors ``metadata`` to ``path`` and
    ``sidecar`` to :func:`sidecar_path`, creating the folder. Returns ``path``."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cpu = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    with AtomicFile(path, path.with_name(path.name + ".tmp")) as tmp:
        save_file(cpu, str(tmp), metadata=metadata)
    side = sidecar_path(path)
    write_bytes_atomic(side, json.dumps(sidecar, indent=1, sort_keys=True, default=str).encode(), fsync=False,
                       tmp=side.with_name(side.name + ".tmp"))
    return path


def load_weights(path: str | os.PathLike, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Every tensor of the safetensors file ``path``; an unreadable file is a one-line error."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device=device)
    except (SafetensorError, OSError) as e:
        raise MdnexError(path, f"unreadable safetensors file ({e})") from None


def load_state(model: torch.nn.Module, state: Mapping[str, torch.Tensor], path: str | os.PathLike) -> None:
    """Load ``state`` into ``model``; a missing or unexpected key or a NaN / inf tensor is a
    one-line error naming ``path``."""
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise MdnexError(path, f"weights do not match the config ({len(missing)} missing, "
                               f"{len(unexpected)} unexpected, e.g. {(missing or unexpected)[0]})")
    for k, v in state.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise MdnexError(path, f"tensor {k} holds NaN or inf")
