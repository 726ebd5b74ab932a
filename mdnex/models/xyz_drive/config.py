"""XYZ-Drive configurations: the paper's sizes, a tiny CPU-trainable twin, and the Table 1 ablations.

A config fixes the architecture, the inputs it sees, the loss weights and the data share
used for training. ``paper()`` reproduces the published sizes (ViT-H/14 at 224 px, Swin-T at
256 px with window 8, the Llama-3.2-11B-Vision language model); ``tiny()`` keeps every part
and connection but shrinks widths so it trains on a 2-core CPU in minutes.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.sim.observation import EGO_FIELDS

VISION_KINDS = ("vit_h14", "vit_b16", "resnet50")
FUSION_KINDS = ("cross_attention", "concat", "late")


@dataclass(frozen=True)
class VisionSpec:
    """Camera encoder sizes. ``kind`` picks ViT (patch tokens, no class token) or ResNet (last stage grid)."""

    kind: str = "vit"               # vit | resnet
    image_px: int = 224
    patch_px: int = 14
    hidden: int = 1280
    layers: int = 32
    heads: int = 16
    ffn: int = 5120
    resnet_depths: tuple[int, ...] = (3, 4, 6, 3)
    resnet_widths: tuple[int, ...] = (256, 512, 1024, 2048)
    resnet_stem: int = 64

    def __post_init__(self) -> None:
        if self.kind not in ("vit", "resnet"):
            raise ValueError(f"VisionSpec.kind must be vit or resnet, got {self.kind!r}")
        if self.kind == "vit" and (self.image_px % self.patch_px or self.hidden % self.heads):
            raise ValueError("VisionSpec: image_px must be a multiple of patch_px and hidden of heads")
        if len(self.resnet_depths) != len(self.resnet_widths):
            raise ValueError("VisionSpec: resnet_depths and resnet_widths differ in length")

    @property
    def out_dim(self) -> int:
        return self.hidden if self.kind == "vit" else self.resnet_widths[-1]


@dataclass(frozen=True)
class MapSpec:
    """Swin map encoder over the BEV layers as input channels (window 8, patch 4)."""

    embed: int = 96
    depths: tuple[int, ...] = (2, 2, 6, 2)
    heads: tuple[int, ...] = (3, 6, 12, 24)
    window: int = 8
    patch_px: int = 4

    def __post_init__(self) -> None:
        if len(self.depths) != len(self.heads):
            raise ValueError("MapSpec: depths and heads differ in length")
        for i, h in enumerate(self.heads):
            if (self.embed * 2 ** i) % h:
                raise ValueError(f"MapSpec: stage {i} width {self.embed * 2 ** i} is not divisible by {h} heads")

    @property
    def out_dim(self) -> int:
        return self.embed * 2 ** (len(self.depths) - 1)


@dataclass(frozen=True)
class BackboneSpec:
    """Language model: the Mllama text stack (self-attention layers plus gated cross-attention layers).

    ``n_trainable_layers`` upper decoder layers (and the final norm) train; the rest, the
    embeddings, the LM head and the Mllama vision tower stay frozen.
    """

    vocab_size: int = 128256
    hidden: int = 4096
    layers: int = 40
    heads: int = 32
    kv_heads: int = 8
    ffn: int = 14336
    cross_attention_layers: tuple[int, ...] = (3, 8, 13, 18, 23, 28, 33, 38)
    rope_theta: float = 500000.0
    n_trainable_layers: int = 15
    train_embeddings: bool = False          # token embeddings + LM head (True only without pretrained weights)
    # the Mllama vision tower kept inside the backbone (its weights ship with the checkpoint)
    vision_hidden: int = 1280
    vision_layers: int = 32
    vision_global_layers: int = 8
    vision_heads: int = 16
    vision_ffn: int = 5120
    vision_image_px: int = 560
    vision_patch_px: int = 14
    vision_intermediate: tuple[int, ...] = (3, 7, 15, 23, 30)
    vision_output_dim: int = 7680

    def __post_init__(self) -> None:
        if not 0 <= self.n_trainable_layers <= self.layers:
            raise ValueError(f"BackboneSpec.n_trainable_layers must be in [0, {self.layers}]")
        if self.hidden % self.heads or self.heads % self.kv_heads:
            raise ValueError("BackboneSpec: hidden % heads and heads % kv_heads must be 0")
        if any(not 0 <= i < self.layers for i in self.cross_attention_layers):
            raise ValueError("BackboneSpec.cross_attention_layers out of range")


@dataclass(frozen=True)
class XYZDriveConfig:
    """The full model + training recipe. Every Table 1 ablation is one field change (see ABLATIONS)."""

    name: str = "paper"
    vision_encoder: str = "vit_h14"          # vit_h14 | vit_b16 | resnet50
    vision_specs: tuple[tuple[str, VisionSpec], ...] = ()
    map: MapSpec = field(default_factory=MapSpec)
    backbone: BackboneSpec = field(default_factory=BackboneSpec)
    d_model: int = 4096                      # mixer width = backbone hidden
    mixer_heads: int = 32
    mixer_ffn: int = 8192
    mixer_depth: int = 3
    goal_tokens: int = 8                     # k
    goal_prompt_max_tokens: int = 48
    use_goal: bool = True                    # A1 removes the goal tokens
    use_map: bool = True                     # A2 removes the map tokens
    use_vision: bool = True
    use_ego: bool = True                     # ego-state token
    # no wheel angle / yaw rate: the model would learn to copy the last command
    ego_inputs: tuple[str, ...] = ("speed_mps", "accel_mps2")
    goal_numeric: bool = True                # Fourier features of the waypoint added to the goal queries
    fusion: str = "cross_attention"          # cross_attention | concat (B1) | late (B2)
    head_hidden: int = 1024
    speed_residual: bool = True              # speed_norm = v_now / v_max + 0.1 tanh(o) (needs use_ego)
    map_resolution_mpp: float = C.BEV_RESOLUTION_MPP   # 0.1 (paper), E1 0.4, E2 0.05; tile = 25.6 m
    bev_layers: tuple[str, ...] = C.BEV_LAYERS
    explanation_max_tokens: int = 16
    max_steer_rad: float = 0.6               # rules v1 front-wheel clip; the act head spans +-this
    v_max_mps: float = 30.0                  # rules v1: speed_norm 1.0
    monitor_width: int = 32
    # training recipe (ablations F1/F2/G1/G2 change these)
    train_fraction: float = 1.0
    w_smooth: float = 0.1
    w_coll: float = 0.05
    w_explain: float = 0.1
    w_conf: float = 0.05
    coll_horizon_s: float = 2.0
    seed: int = 0
    tokenizer: str = "bundled"               # bundled | path to a Llama-3 tokenizer folder

    def __post_init__(self) -> None:
        if self.vision_encoder not in VISION_KINDS:
            raise ValueError(f"vision_encoder must be one of {VISION_KINDS}, got {self.vision_encoder!r}")
        if self.fusion not in FUSION_KINDS:
            raise ValueError(f"fusion must be one of {FUSION_KINDS}, got {self.fusion!r}")
        if self.mixer_depth < 1 or self.goal_tokens < 1:
            raise ValueError("mixer_depth and goal_tokens must be >= 1")
        if self.d_model != self.backbone.hidden:
            raise ValueError("d_model must equal the backbone hidden size (fused tokens enter it directly)")
        if self.d_model % self.mixer_heads:
            raise ValueError("d_model must be divisible by mixer_heads")
        if not 0.0 < self.train_fraction <= 1.0:
            raise ValueError("train_fraction must be in (0, 1]")
        if self.map_resolution_mpp not in C.BEV_RESOLUTIONS_MPP:
            raise ValueError(f"map_resolution_mpp must be one of {C.BEV_RESOLUTIONS_MPP}")
        if not self.bev_layers or not set(self.bev_layers) <= set(C.BEV_LAYERS):
            raise ValueError(f"bev_layers must be a non-empty subset of {C.BEV_LAYERS}")
        if not (self.use_vision or self.use_map):
            raise ValueError("at least one of use_vision / use_map is needed (the mixer needs keys)")
        if self.vision_encoder not in dict(self.vision_specs):
            raise ValueError(f"no VisionSpec for {self.vision_encoder!r}")

        if not set(self.ego_inputs) <= set(EGO_FIELDS):
            raise ValueError(f"ego_inputs must be a subset of {EGO_FIELDS}")
        for w in (self.w_smooth, self.w_coll, self.w_explain, self.w_conf):
            if w < 0:
                raise ValueError("loss weights must be >= 0")

    # --- derived ------------------------------------------------------------------------------
    @property
    def vision(self) -> VisionSpec:
        return dict(self.vision_specs)[self.vision_encoder]

    @property
    def map_px(self) -> int:
        """Side of the map tile fed to the Swin encoder [px] (25.6 m / resolution)."""
        return {0.05: 512, 0.1: 256, 0.4: 64}[self.map_resolution_mpp]

    def replace(self, **changes) -> XYZDriveConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> XYZDriveConfig:
        d = dict(d)
        d["map"] = MapSpec(**_tuples(d["map"]))
        d["backbone"] = BackboneSpec(**_tuples(d["backbone"]))
        d["vision_specs"] = tuple((k, VisionSpec(**_tuples(v))) for k, v in d["vision_specs"])
        d["bev_layers"] = tuple(d["bev_layers"])
        d["ego_inputs"] = tuple(d["ego_inputs"])
        return cls(**d)


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


# --- presets ---------------------------------------------------------------------------------

PAPER_VISION = (
    ("vit_h14", VisionSpec("vit", 224, 14, 1280, 32, 16, 5120)),
    ("vit_b16", VisionSpec("vit", 224, 16, 768, 12, 12, 3072)),
    ("resnet50", VisionSpec("resnet", 224)),
)
TINY_VISION = (
    ("vit_h14", VisionSpec("vit", 112, 14, 96, 2, 4, 192)),
    ("vit_b16", VisionSpec("vit", 112, 16, 64, 2, 4, 128)),
    ("resnet50", VisionSpec("resnet", 112, resnet_depths=(1, 1, 1, 1), resnet_widths=(32, 64, 128, 128),
                            resnet_stem=16)),
)


def paper() -> XYZDriveConfig:
    """The published sizes: ViT-H/14 @224, Swin-T @256 window 8, Llama-3.2-11B-Vision (top 15 layers train)."""
    return XYZDriveConfig(name="paper", vision_specs=PAPER_VISION)


def tiny() -> XYZDriveConfig:
    """Same structure, small widths: about 2 M parameters, trains on a 2-core CPU in minutes."""
    bb = BackboneSpec(vocab_size=384, train_embeddings=True, hidden=128, layers=4, heads=4, kv_heads=2, ffn=256,
                      cross_attention_layers=(1,), rope_theta=10000.0, n_trainable_layers=2,
                      vision_hidden=32, vision_layers=2, vision_global_layers=1, vision_heads=4, vision_ffn=64,
                      vision_image_px=28, vision_patch_px=14, vision_intermediate=(0,), vision_output_dim=64)
    return XYZDriveConfig(name="tiny", vision_specs=TINY_VISION,
                          map=MapSpec(embed=24, depths=(1, 1, 1, 1), heads=(1, 2, 4, 8), patch_px=8),
                          backbone=bb, d_model=128, mixer_heads=4, mixer_ffn=256, head_hidden=128,
                          monitor_width=16)


PRESETS: dict[str, Callable[[], XYZDriveConfig]] = {"paper": paper, "tiny": tiny}


def get_config(name: str) -> XYZDriveConfig:
    if name not in PRESETS:
        raise MdnexError(name, f"unknown XYZ-Drive config (known: {', '.join(PRESETS)})")
    return PRESETS[name]()


# --- Table 1 ablations -------------------------------------------------------------------------


@dataclass(frozen=True)
class Ablation:
    """One row of the paper's Table 1: a config transform, its label and the reported SR / SPL."""

    id: str
    label: str
    transform: Callable[[XYZDriveConfig], XYZDriveConfig]
    reported_sr: float
    reported_spl: float

    def apply(self, config: XYZDriveConfig) -> XYZDriveConfig:
        out = self.transform(config)
        return out.replace(name=f"{config.name}-{self.id}")


def _frozen(c: XYZDriveConfig) -> XYZDriveConfig:
    """D1: every backbone parameter frozen, token embeddings and LM head included."""
    return c.replace(backbone=dataclasses.replace(c.backbone, n_trainable_layers=0, train_embeddings=False))


ROUTE_FREE_BEV_LAYERS = tuple(n for n in C.BEV_LAYERS if n != "route")
"""The BEV layers without the route polyline: A1 and A3 keep no route information in any input."""


def _no_goal(c: XYZDriveConfig) -> XYZDriveConfig:
    """A1: no goal tokens and no BEV route layer (the route would otherwise reach the model as a map layer)."""
    return c.replace(use_goal=False, bev_layers=ROUTE_FREE_BEV_LAYERS)


def _vision_only(c: XYZDriveConfig) -> XYZDriveConfig:
    """A3: the camera alone: no map, goal or ego-state tokens."""
    return c.replace(use_map=False, use_goal=False, use_ego=False)


_ROWS = (
    ("A1", "no goal tokens", _no_goal, 90, 0.75),
    ("A2", "no map tokens", lambda c: c.replace(use_map=False), 88, 0.73),
    ("A3", "vision only", _vision_only, 84, 0.70),
    ("B1", "concatenation instead of cross-attention", lambda c: c.replace(fusion="concat"), 92, 0.77),
    ("B2", "late fusion (after the LLM)", lambda c: c.replace(fusion="late"), 91, 0.76),
    ("C1", "ViT-B/16 vision encoder", lambda c: c.replace(vision_encoder="vit_b16"), 93, 0.78),
    ("C2", "ResNet-50 vision encoder", lambda c: c.replace(vision_encoder="resnet50"), 90, 0.74),
    ("D1", "VLM frozen", _frozen, 90, 0.75),
    ("D2", "mixer depth 1", lambda c: c.replace(mixer_depth=1), 91, 0.76),
    ("E1", "map at 0.4 m/px", lambda c: c.replace(map_resolution_mpp=0.4), 90, 0.74),
    ("E2", "map at 0.05 m/px", lambda c: c.replace(map_resolution_mpp=0.05), 95, 0.79),
    ("F1", "50% of the training data", lambda c: c.replace(train_fraction=0.5), 89, 0.72),
    ("F2", "25% of the training data", lambda c: c.replace(train_fraction=0.25), 83, 0.67),
    ("G1", "no temporal smoothness loss", lambda c: c.replace(w_smooth=0.0), 92, 0.77),
    ("G2", "no collision penalty", lambda c: c.replace(w_coll=0.0), 93, 0.77),
)

ABLATIONS: dict[str, Ablation] = {r[0]: Ablation(*r) for r in _ROWS}
"""Table 1 of arXiv 2507.23064: id -> :class:`Ablation` (reported SR in %, SPL; full model 95 / 0.80)."""
REPORTED_FULL = {"sr": 95, "spl": 0.80}


def apply_ablation(config: XYZDriveConfig, ablation_id: str | None) -> XYZDriveConfig:
    if not ablation_id:
        return config
    if ablation_id not in ABLATIONS:
        raise MdnexError(ablation_id, f"unknown ablation (known: {', '.join(ABLATIONS)})")
    return ABLATIONS[ablation_id].apply(config)
