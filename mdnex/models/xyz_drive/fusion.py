"""Goal tokens and the goal-centred cross-attention mixer.

Goal tokens: the waypoint prompt's token embeddings, pooled by k learned queries into k
tokens (optionally plus Fourier features of the numeric waypoint). Mixer: the goal
tokens are the only queries; keys/values are the concatenated camera + map tokens.
"""

from __future__ import annotations

import math

import torch
from torch import nn

N_FOURIER = 8
GOAL_SCALES_M = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0)


def fourier_goal(goal_xyyaw: torch.Tensor) -> torch.Tensor:
    """(B, 3) waypoint x_fwd [m], y_left [m], rel yaw [rad] -> (B, 3 + 4*8 + 2) features."""
    x, y, yaw = goal_xyyaw.unbind(-1)
    scales = torch.tensor(GOAL_SCALES_M, dtype=goal_xyyaw.dtype, device=goal_xyyaw.device)
    ang = torch.stack([x, y], -1)[..., None] / scales * math.pi          # (B, 2, 8)
    feats = [torch.stack([x / 32.0, y / 32.0, yaw], -1), ang.sin().flatten(1), ang.cos().flatten(1),
             torch.stack([yaw.sin(), yaw.cos()], -1)]
    return torch.cat(feats, -1)


FOURIER_DIM = 3 + 4 * N_FOURIER + 2


class GoalEmbedding(nn.Module):
    """Prompt token embeddings (B, L, d) + mask -> k goal tokens (B, k, d)."""

    def __init__(self, d_model: int, k: int, heads: int, max_len: int, numeric: bool):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(k, d_model) * 0.02)
        self.pos = nn.Parameter(torch.randn(max_len, d_model) * 0.02)
        self.attn = nn.MultiheadAttention(d_model, heads, batch_first=True)
        self.norm_kv = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, 2 * d_model), nn.GELU(),
                                 nn.Linear(2 * d_model, d_model))
        self.numeric = nn.Linear(FOURIER_DIM, d_model) if numeric else None

    def forward(self, prompt_emb: torch.Tensor, prompt_mask: torch.Tensor,
                goal_xyyaw: torch.Tensor | None) -> torch.Tensor:
        b, n, _ = prompt_emb.shape
        kv = self.norm_kv(prompt_emb + self.pos[:n])
        q = self.queries.unsqueeze(0).expand(b, -1, -1)
        if self.numeric is not None and goal_xyyaw is not None:
            q = q + self.numeric(fourier_goal(goal_xyyaw)).unsqueeze(1)
        g, _ = self.attn(q, kv, kv, key_padding_mask=~prompt_mask, need_weights=False)
        g = q + g
        return g + self.mlp(g)


class MixerBlock(nn.Module):
    """Pre-norm cross-attention (goal queries -> scene keys/values) + feed-forward, both residual."""

    def __init__(self, d_model: int, heads: int, ffn: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_kv = nn.LayerNorm(d_model)
        self.attn = nn.MultiheadAttention(d_model, heads, batch_first=True)
        self.norm_ff = nn.LayerNorm(d_model)
        self.ff = nn.Sequential(nn.Linear(d_model, ffn), nn.GELU(), nn.Linear(ffn, d_model))

    def forward(self, q: torch.Tensor, kv: torch.Tensor, return_weights: bool = False):
        kvn = self.norm_kv(kv)
        a, w = self.attn(self.norm_q(q), kvn, kvn, need_weights=return_weights)
        q = q + a
        q = q + self.ff(self.norm_ff(q))
        return (q, w) if return_weights else q


class GoalMixer(nn.Module):
    """A stack of ``depth`` mixer blocks: (B, k, d) queries over (B, N, d) scene tokens -> (B, k, d)."""

    def __init__(self, d_model: int, heads: int, ffn: int, depth: int):
        super().__init__()
        self.blocks = nn.ModuleList(MixerBlock(d_model, heads, ffn) for _ in range(depth))

    def forward(self, q: torch.Tensor, kv: torch.Tensor, return_weights: bool = False):
        weights = []
        for blk in self.blocks:
            if return_weights:
                q, w = blk(q, kv, True)
                weights.append(w)
            else:
                q = blk(q, kv)
        return (q, weights) if return_weights else q
