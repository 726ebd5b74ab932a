"""The composite training loss of XYZ-Drive (defined precisely in docs/training.md).

L = L_act + w_smooth * L_smooth + w_coll * L_coll  (paper: w_smooth 0.1, w_coll 0.05)
    + w_explain * L_explain + w_conf * L_conf        (explanation and confidence heads)
The collision monitor is trained beside it with its own BCE (detached inputs).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from mdnex.sim.bicycle import RolloutModel

COLL_TAU_M = 0.5
"""Softness of the clearance term [m]: sigma(-clearance / tau) rises from 0 (clear) to 1 (deep overlap)."""


def action_vector(steer_rad: torch.Tensor, speed_norm: torch.Tensor, max_steer_rad: float) -> torch.Tensor:
    """(B,) steering [rad] and speed_norm -> (B, 2) in comparable units: (steer / max_steer, speed_norm)."""
    return torch.stack([steer_rad / max_steer_rad, speed_norm], -1)


def act_loss(pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Mean squared L2 distance between (B, 2) normalised actions."""
    return ((pred - label) ** 2).sum(-1).mean()


def smooth_loss(pred: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
    """Mean squared L2 change of the predicted normalised action between consecutive query frames."""
    if len(pred) == 0:
        return pred.new_zeros(())
    return ((nxt - pred) ** 2).sum(-1).mean()


def rollout_torch(v0: torch.Tensor, steer_rad: torch.Tensor, speed_norm: torch.Tensor, wheelbase_m: torch.Tensor,
                  model: RolloutModel, steps: int) -> torch.Tensor:
    """Differentiable constant-control bicycle rollout from the ego origin: (B, T, 3) x, y, yaw.

    Same speed law and steering clip as ``mdnex.sim.bicycle.step``; the arc is advanced in
    its chord-midpoint form (x += ds cos(yaw + dpsi/2)), exact up to O(dpsi^2) in length.
    """
    dt = model.dt_s
    x, y, yaw = torch.zeros_like(v0), torch.zeros_like(v0), torch.zeros_like(v0)
    v = v0
    kappa = torch.tan(steer_rad.clamp(-model.max_steer_rad, model.max_steer_rad)) / wheelbase_m
    v_cmd = speed_norm * model.v_max_mps
    out = []
    for _ in range(steps):
        dv = (v_cmd - v).clamp(-model.max_decel_mps2 * dt, model.max_accel_mps2 * dt)
        v = (v + dv).clamp(0.0, model.v_max_mps)
        ds = v * dt
        dpsi = kappa * ds
        mid = yaw + 0.5 * dpsi
        x = x + ds * torch.cos(mid)
        y = y + ds * torch.sin(mid)
        yaw = yaw + dpsi
        out.append(torch.stack([x, y, yaw], -1))
    return torch.stack(out, 1)


def ego_discs(poses: torch.Tensor, vehicle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Three discs covering the ego box at each pose: centres (B, T, 3, 2) [m], radius (B,) [m].

    ``vehicle``: (B, 4) length, width, rear_axle_to_center, wheelbase [m].
    """
    L, W, off = vehicle[:, 0], vehicle[:, 1], vehicle[:, 2]
    r = torch.sqrt((L / 6) ** 2 + (W / 2) ** 2)
    offs = torch.stack([off - L / 3, off, off + L / 3], -1)            # (B, 3) along the heading
    c, s = torch.cos(poses[..., 2])[..., None], torch.sin(poses[..., 2])[..., None]
    cx = poses[..., 0, None] + c * offs[:, None]
    cy = poses[..., 1, None] + s * offs[:, None]
    return torch.stack([cx, cy], -1), r


def clearance(poses: torch.Tensor, vehicle: torch.Tensor, obstacles: torch.Tensor) -> torch.Tensor:
    """Smallest disc-to-disc clearance per sample and step [m]: (B, T). Negative = overlap.

    ``obstacles``: (B, T, K, 3) agent discs x, y, r in the ego frame of the query (r = 0: padding).
    """
    centres, r = ego_discs(poses, vehicle)                              # (B, T, 3, 2)
    d = torch.linalg.norm(centres[:, :, :, None, :] - obstacles[:, :, None, :, :2], dim=-1)  # (B,T,3,K)
    valid = obstacles[..., 2] > 0
    gap = d - r[:, None, None, None] - obstacles[:, :, None, :, 2]
    gap = torch.where(valid[:, :, None, :], gap, torch.full_like(gap, 1e3))
    return gap.amin(dim=(2, 3))


def collision_loss(steer_rad, speed_norm, ego, vehicle, obstacles, model: RolloutModel,
                   tau_m: float = COLL_TAU_M, expert: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Collision penalty of the predicted 2 s trajectory, and the hard contact flag (B,).

    The predicted action is held for ``obstacles.shape[1]`` steps from the logged speed.
    ``h_i`` = 1 when any ego disc overlaps any agent disc at any step (the paper's fixed
    cost). The fixed cost has no gradient, so it is applied as ``h_i * (1 + speed_norm_i +
    max_t sigmoid(-clearance_t / tau))``: on a colliding sample, commanding less speed and
    steering towards more clearance both lower the cost; non-colliding samples cost 0.

    ``expert`` (B, 2) steer_rad, speed_norm: samples whose *expert* action, held the same way,
    also collides are not penalised — there the contact is an artefact of holding the controls
    for 2 s (e.g. behind a braking lead car), and penalising it would bias every speed command
    low, which a speed head acting on the current speed integrates into a standstill.
    """
    poses = rollout_torch(ego[:, 0], steer_rad, speed_norm, vehicle[:, 3], model, obstacles.shape[1])
    gap = clearance(poses, vehicle, obstacles)
    hard = (gap.amin(1) < 0).detach()
    if expert is not None:
        with torch.no_grad():
            ref = rollout_torch(ego[:, 0], expert[:, 0], expert[:, 1], vehicle[:, 3], model, obstacles.shape[1])
            hard = hard & ~(clearance(ref, vehicle, obstacles).amin(1) < 0)
    soft = torch.sigmoid(-gap / tau_m).amax(1)
    cost = hard.float() * (1.0 + speed_norm + soft)
    return cost.mean(), hard


def explain_loss(logits: torch.Tensor, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Token cross-entropy of the explanation (teacher forcing), over real tokens incl. the end token."""
    if not bool(mask.any()):
        return logits.new_zeros(())
    return F.cross_entropy(logits[mask], ids[mask])


def confidence_loss(conf_logit: torch.Tensor, pred: torch.Tensor, label: torch.Tensor,
                    tol: float = 0.05) -> torch.Tensor:
    """BCE of the confidence logit against 'the action is within ``tol`` (L1, normalised) of the label'."""
    target = ((pred.detach() - label).abs().sum(-1) < tol).float()
    return F.binary_cross_entropy_with_logits(conf_logit, target)
