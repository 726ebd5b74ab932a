"""XYZ-Drive, the bundled reference model (arXiv 2507.23064): goal-centred cross-attention over
camera + BEV-map tokens, fused into a partially fine-tuned Llama-3.2-11B-Vision, with act and
reason heads and an external collision monitor. See docs/model.md.
"""

from __future__ import annotations

from pathlib import Path

from mdnex.models.xyz_drive.config import (
    ABLATIONS,
    PRESETS,
    Ablation,
    XYZDriveConfig,
    apply_ablation,
    get_config,
    paper,
    tiny,
)

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "tiny.safetensors"


def build_model(config: XYZDriveConfig, vocab: list[str] | None = None, weights: dict[str, str] | None = None,
                device: str | None = None):
    """Build an :class:`XYZDrive` (random init, or real weights from local folders).

    ``weights``: optional ``{"backbone": <Llama-3.2-11B-Vision folder>, "vision": <ViT folder>}``;
    a backbone folder also provides the Llama-3 tokenizer. ``device="meta"`` builds without memory.
    """
    import torch

    from mdnex.models.xyz_drive.model import XYZDrive
    from mdnex.models.xyz_drive.tokenizer import load_tokenizer

    weights = weights or {}
    tok_spec = weights.get("backbone") or config.tokenizer
    if weights.get("backbone"):
        config = config.replace(tokenizer=weights["backbone"])
    tok = load_tokenizer(tok_spec, vocab)
    torch.manual_seed(config.seed)
    if device == "meta":
        with torch.device("meta"):
            return XYZDrive(config, tok, {})
    model = XYZDrive(config, tok, weights)
    return model.to(device) if device else model


def count_params(module) -> tuple[int, int]:
    """(total, trainable) parameter counts of a module, a parameter, or a list of them (None = 0)."""
    import torch

    if module is None:
        return 0, 0
    if isinstance(module, (list, tuple)):
        t = [count_params(m) for m in module]
        return sum(a for a, _ in t), sum(b for _, b in t)
    params = [module] if isinstance(module, torch.nn.Parameter) else list(module.parameters())
    return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)


def info(config: XYZDriveConfig | str = "paper") -> dict:
    """Parameter counts per part (total and trainable), built on the meta device (no memory)."""
    if isinstance(config, str):
        config = get_config(config)
    model = build_model(config, device="meta")
    parts = {}
    for name, mod in model.parts().items():
        total, train = count_params(mod)
        parts[name] = {"total": total, "trainable": train}
    bb = [v for k, v in parts.items() if k.startswith("backbone_")]
    total, train = count_params(model)
    return {"config": config.name, "parts": parts,
            "backbone": {"total": sum(p["total"] for p in bb), "trainable": sum(p["trainable"] for p in bb)},
            "total": total, "trainable": train,
            "tokens": {"vision": model.vision.n_tokens if model.vision is not None else 0,
                       "map": model.map_encoder.n_tokens if model.map_encoder is not None else 0,
                       "goal": config.goal_tokens}}


def __getattr__(name: str):
    if name == "XYZDrivePlugin":  # lazy: importing the configs must not import torch
        from mdnex.models.xyz_drive.plugin import XYZDrivePlugin

        return XYZDrivePlugin
    raise AttributeError(name)


__all__ = ["XYZDrivePlugin", "ABLATIONS", "Ablation", "PRESETS", "XYZDriveConfig", "apply_ablation", "build_model",
           "count_params", "get_config", "info", "paper", "tiny", "DEFAULT_CHECKPOINT"]
