"""Modality encoders built from transformers' own classes (no timm / torchvision).

Camera: ViT (patch tokens, class token dropped) or ResNet (last-stage grid as tokens).
Map: Swin over the BEV layers as input channels. Both project to the model width ``d``.
"""

from __future__ import annotations

import torch
from torch import nn

from mdnex.models.xyz_drive.config import MapSpec, VisionSpec

IMAGE_MEAN = 0.5
IMAGE_STD = 0.5
"""Camera pixels arrive as RGB in [0, 1] (``mdnex.io.torch_dataset`` convention) and are normalised
to (rgb - 0.5) / 0.5 inside the encoder."""


def vision_tokens(spec: VisionSpec) -> int:
    if spec.kind == "vit":
        return (spec.image_px // spec.patch_px) ** 2
    side = -(-spec.image_px // 32)  # ResNet reduces by 32
    return side * side


def map_stages(spec: MapSpec, map_px: int) -> int:
    """Swin stages used for a tile: stop before a stage would be smaller than the window
    (transformers' Swin cannot shrink its window below the configured size)."""
    side = map_px // spec.patch_px
    k = 1
    while k < len(spec.depths) and side // 2 >= spec.window:
        side //= 2
        k += 1
    return k


def map_tokens(spec: MapSpec, map_px: int) -> int:
    side = (map_px // spec.patch_px) >> (map_stages(spec, map_px) - 1)
    return side * side


class VisionEncoder(nn.Module):
    """(B, 3, H, W) normalised RGB -> (B, N, d) camera tokens."""

    def __init__(self, spec: VisionSpec, d_model: int):
        super().__init__()
        self.spec = spec
        if spec.kind == "vit":
            from transformers import ViTConfig, ViTModel

            cfg = ViTConfig(image_size=spec.image_px, patch_size=spec.patch_px, num_channels=3,
                            hidden_size=spec.hidden, num_hidden_layers=spec.layers,
                            num_attention_heads=spec.heads, intermediate_size=spec.ffn)
            self.net = ViTModel(cfg, add_pooling_layer=False)
        else:
            from transformers import ResNetConfig, ResNetModel

            cfg = ResNetConfig(num_channels=3, embedding_size=spec.resnet_stem,
                               hidden_sizes=list(spec.resnet_widths), depths=list(spec.resnet_depths),
                               layer_type="bottleneck")
            self.net = ResNetModel(cfg)
        self.proj = nn.Sequential(nn.LayerNorm(spec.out_dim), nn.Linear(spec.out_dim, d_model))
        self.n_tokens = vision_tokens(spec)

    def load_pretrained(self, path: str) -> None:
        """Replace the trunk by weights from a local transformers checkpoint folder."""
        cls = type(self.net)
        self.net = cls.from_pretrained(path, local_files_only=True, **(
            {"add_pooling_layer": False} if self.spec.kind == "vit" else {}))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, N, d)."""
        images = (images - IMAGE_MEAN) / IMAGE_STD
        px = self.spec.image_px
        if images.shape[-1] != px or images.shape[-2] != px:
            images = nn.functional.interpolate(images, size=(px, px), mode="bilinear", align_corners=False,
                                               antialias=True)
        if self.spec.kind == "vit":
            h = self.net(pixel_values=images).last_hidden_state[:, 1:]   # drop the class token
        else:
            h = self.net(pixel_values=images).last_hidden_state.flatten(2).transpose(1, 2)
        return self.proj(h)


def map_tile(bev: torch.Tensor, map_px: int) -> torch.Tensor:
    """Stored 0.1 m/px crops (B, C, 256, 256) -> the 25.6 m tile at ``map_px`` (64: 0.4 m/px, 512: 0.05 m/px).

    0.4 m/px is an any-coverage rasterisation (4 x 4 max-pool); 0.05 m/px repeats pixels, since
    the simulator renders 0.1 m/px crops only (the same transform is used in training).
    """
    s = bev.shape[-1]
    if map_px == s:
        return bev
    if map_px < s:
        return nn.functional.max_pool2d(bev, s // map_px)
    return nn.functional.interpolate(bev, scale_factor=map_px // s, mode="nearest")


class MapEncoder(nn.Module):
    """(B, C, 256, 256) binary BEV layers (heading-up, ego-centred, 0.1 m/px) -> (B, N, d) map tokens."""

    def __init__(self, spec: MapSpec, n_layers: int, map_px: int, d_model: int):
        super().__init__()
        from transformers import SwinConfig, SwinModel

        k = map_stages(spec, map_px)
        cfg = SwinConfig(image_size=map_px, patch_size=spec.patch_px, num_channels=n_layers,
                         embed_dim=spec.embed, depths=list(spec.depths[:k]), num_heads=list(spec.heads[:k]),
                         window_size=spec.window)
        self.net = SwinModel(cfg, add_pooling_layer=False)
        self.map_px = map_px
        self.n_tokens = map_tokens(spec, map_px)
        out_dim = spec.embed * 2 ** (k - 1)
        self.proj = nn.Sequential(nn.LayerNorm(out_dim), nn.Linear(out_dim, d_model))
        # Swin's last stage has only relative positions; the mixer needs absolute ones (ahead/left)
        self.pos = nn.Parameter(torch.zeros(self.n_tokens, d_model))
        nn.init.normal_(self.pos, std=0.02)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        h = self.net(pixel_values=map_tile(bev, self.map_px)).last_hidden_state
        return self.proj(h) + self.pos
