"""The language backbone: transformers' Mllama (Llama-3.2-Vision) model, fed fused tokens as embeddings.

Only the text stack runs: fused tokens enter as ``inputs_embeds``; without
``cross_attention_states`` Mllama skips its gated cross-attention layers, so the camera path
of XYZ-Drive (ViT-H -> mixer) replaces the Mllama vision tower, which stays frozen and unused.
"""

from __future__ import annotations

import torch
from torch import nn

from mdnex.models.xyz_drive.config import BackboneSpec
from mdnex.models.xyz_drive.tokenizer import BOS, EOS, PAD


def mllama_config(spec: BackboneSpec, pad_id: int = PAD, bos_id: int = BOS, eos_id: int = EOS):
    from transformers import MllamaConfig

    text = dict(vocab_size=spec.vocab_size, hidden_size=spec.hidden, num_hidden_layers=spec.layers,
                num_attention_heads=spec.heads, num_key_value_heads=spec.kv_heads,
                intermediate_size=spec.ffn, cross_attention_layers=list(spec.cross_attention_layers),
                rope_theta=spec.rope_theta, pad_token_id=pad_id, bos_token_id=bos_id, eos_token_id=eos_id)
    vision = dict(hidden_size=spec.vision_hidden, num_hidden_layers=spec.vision_layers,
                  num_global_layers=spec.vision_global_layers, attention_heads=spec.vision_heads,
                  intermediate_size=spec.vision_ffn, image_size=spec.vision_image_px,
                  patch_size=spec.vision_patch_px, intermediate_layers_indices=list(spec.vision_intermediate),
                  vision_output_dim=spec.vision_output_dim)
    image_token = spec.vocab_size - 1 if spec.vocab_size < 128256 else 128256
    return MllamaConfig(text_config=text, vision_config=vision, image_token_index=image_token)


class Backbone(nn.Module):
    """Mllama with a frozen lower part and ``n_trainable_layers`` trainable upper decoder layers."""

    def __init__(self, spec: BackboneSpec, pretrained: str | None = None):
        super().__init__()
        from transformers import MllamaForConditionalGeneration

        self.spec = spec
        if pretrained:
            self.lm = MllamaForConditionalGeneration.from_pretrained(pretrained, local_files_only=True,
                                                                     torch_dtype=torch.bfloat16)
        else:
            self.lm = MllamaForConditionalGeneration(mllama_config(spec))
        self.apply_freeze()

    @property
    def text(self) -> nn.Module:
        return self.lm.model.language_model

    @property
    def lm_head(self) -> nn.Module:
        return self.lm.lm_head

    def parts(self) -> dict[str, nn.Module]:
        return {"backbone_vision_tower": self.lm.model.vision_model,
                "backbone_projector": self.lm.model.multi_modal_projector,
                "backbone_text": self.text, "backbone_lm_head": self.lm_head}

    def apply_freeze(self) -> None:
        """Freeze everything, then unfreeze the top layers, the final norm (and embeddings if asked)."""
        self.lm.requires_grad_(False)
        k = self.spec.n_trainable_layers
        if k > 0:
            for layer in self.text.layers[len(self.text.layers) - k:]:
                layer.requires_grad_(True)
            self.text.norm.requires_grad_(True)
        if self.spec.train_embeddings:
            self.text.embed_tokens.requires_grad_(True)
            self.lm_head.requires_grad_(True)

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.text.embed_tokens(ids)

    def forward(self, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, hidden) embeddings -> (B, T, hidden) last hidden states (after the final norm)."""
        dtype = self.text.embed_tokens.weight.dtype
        out = self.text(inputs_embeds=inputs_embeds.to(dtype), attention_mask=attention_mask, use_cache=False)
        return out.last_hidden_state.to(inputs_embeds.dtype)

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.lm_head(hidden.to(self.lm_head.weight.dtype)).float()
