"""External collision monitor: a light CNN predicting road-boundary contact within 2 s, and the override rule.

Input of the monitor, per candidate action (steer [rad], speed_norm) held for the horizon:
the BEV drivable surface and road edges at 0.4 m/px (64 x 64, heading-up, ego-centred) plus
the swept footprint of the ego rolled out with the benchmark's bicycle model, and the ego
speed. Output: logit of "the footprint leaves the drivable surface within the horizon".
Its training label is the exact geometric check at 0.1 m/px (:func:`contact_labels`).

The BEV carries no agents, so the monitor judges map contact only; agent contact is the
job of the training-time collision penalty (see docs/training.md).

Override rule (:func:`override_actions`): keep the model's action unless the monitor's
contact probability is >= ``p_contact`` (0.5) *and* the act head's confidence is below
``min_confidence`` (0.8). Otherwise try the steering offsets ``STEER_OFFSETS_RAD`` at the
same speed and the same steering at half speed; take the candidate with the lowest contact
probability if it is below ``p_contact`` (ties: smallest change), else brake (speed 0,
steering kept). A crop with no map at all (every layer empty: the "no map" crop of a map-less
episode such as a BDD-X clip) gives the monitor nothing to judge, so it never overrides there.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn

from mdnex import constants as C
from mdnex.format.records import VehicleSpec
from mdnex.geometry.boxes import box_corners, rear_axle_to_box
from mdnex.sim.bicycle import RolloutModel, step

MONITOR_PX = 64
MONITOR_RES_MPP = 0.4
HORIZON_S = 2.0
CONTACT_MIN_PX = 4
"""Swept footprint pixels (0.1 m/px) off the drivable surface that count as contact (0.04 m^2)."""
STEER_OFFSETS_RAD = (-0.3, -0.2, -0.1, -0.05, 0.05, 0.1, 0.2, 0.3)
_DRIVABLE = (C.BEV_LAYERS.index("drivable_area"), C.BEV_LAYERS.index("lane_surface"))
_EDGE = C.BEV_LAYERS.index("road_edge")


def rollout_ego(v0_mps, steer_rad, speed_norm, wheelbase_m, model: RolloutModel,
                horizon_s: float = HORIZON_S) -> np.ndarray:
    """Constant-control rollouts from the ego origin. Inputs broadcast to (B,). Returns (B, T, 3) x, y, yaw."""
    v0, steer, u, wb = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in
                                             (v0_mps, steer_rad, speed_norm, wheelbase_m)))
    n = int(round(horizon_s / model.dt_s))
    x, y, yaw = np.zeros(v0.shape), np.zeros(v0.shape), np.zeros(v0.shape)
    v = v0.copy()
    out = np.empty(v0.shape + (n, 3))
    for t in range(n):
        x, y, yaw, v = step(x, y, yaw, v, steer, u * model.v_max_mps, wb, model)
        out[..., t, 0], out[..., t, 1], out[..., t, 2] = x, y, yaw
    return out


def footprint_corners(poses: np.ndarray, vehicle: VehicleSpec | np.ndarray) -> np.ndarray:
    """(B, T, 3) rear-axle poses -> (B, T, 4, 2) box corners in the same frame [m], in :func:`box_corners` order.

    ``vehicle`` is a VehicleSpec or a (B, 3) array of (length, width, rear_axle_to_center).
    """
    if isinstance(vehicle, VehicleSpec):
        geo = np.array([[vehicle.length_m, vehicle.width_m, vehicle.rear_axle_to_center_m]])
    else:
        geo = np.asarray(vehicle, dtype=np.float64).reshape(-1, 3)
    length, width, off = (geo[:, k, None] for k in range(3))  # (B, 1): one vehicle over all T steps
    yaw = poses[..., 2]
    cx, cy = rear_axle_to_box(poses[..., 0], poses[..., 1], yaw, off)
    return box_corners(cx, cy, yaw, length, width)


def swept_masks(corners: np.ndarray, size_px: int, res_mpp: float) -> np.ndarray:
    """(B, T, 4, 2) ego-frame corners [m] -> (B, S, S) uint8 swept footprint in crop pixels.

    Crop convention as the BEV: pixel (i, j) is ego-frame ((c - i) res, (c - j) res), c = S/2 - 1.
    """
    centre = size_px // 2 - 1
    cols = centre - corners[..., 1] / res_mpp
    rows = centre - corners[..., 0] / res_mpp
    pts = np.round(np.stack([cols, rows], -1) * 16).astype(np.int32)   # 4 fractional bits
    out = np.zeros((corners.shape[0], size_px, size_px), np.uint8)
    for b in range(corners.shape[0]):
        cv2.fillPoly(out[b], list(pts[b]), 1, lineType=cv2.LINE_8, shift=4)
    return out


def contact_labels(bev: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Exact check at 0.1 m/px: does the swept footprint cover >= CONTACT_MIN_PX non-drivable pixels? (B,) bool.

    ``bev``: (B, C, 256, 256) {0, 1} layers in ``constants.BEV_LAYERS`` order.
    """
    swept = swept_masks(corners, bev.shape[-1], C.BEV_RESOLUTION_MPP).astype(bool)
    drivable = (bev[:, _DRIVABLE[0]] | bev[:, _DRIVABLE[1]]).astype(bool)
    return (swept & ~drivable).reshape(len(bev), -1).sum(1) >= CONTACT_MIN_PX


def monitor_inputs(bev: np.ndarray, corners: np.ndarray, v0_mps, steer_rad,
                   speed_norm) -> tuple[np.ndarray, np.ndarray]:
    """BEV (B, C, 256, 256) + candidate footprints -> image (B, 3, 64, 64) float32 and scalars (B, 3)."""
    b = len(bev)
    f = bev.shape[-1] // MONITOR_PX
    drivable = (bev[:, _DRIVABLE[0]] | bev[:, _DRIVABLE[1]]).astype(np.float32)
    drivable = drivable.reshape(b, MONITOR_PX, f, MONITOR_PX, f).mean((2, 4))
    edge = bev[:, _EDGE].reshape(b, MONITOR_PX, f, MONITOR_PX, f).max((2, 4)).astype(np.float32)
    swept = swept_masks(corners, MONITOR_PX, MONITOR_RES_MPP).astype(np.float32)
    img = np.stack([drivable, edge, swept], 1)
    sc = np.stack([np.broadcast_to(np.asarray(v0_mps, np.float64), (b,)) / 30.0,
                   np.broadcast_to(np.asarray(steer_rad, np.float64), (b,)) / 0.6,
                   np.broadcast_to(np.asarray(speed_norm, np.float64), (b,))], 1).astype(np.float32)
    return img, sc


class CollisionMonitor(nn.Module):
    """(B, 3, 64, 64) monitor image + (B, 3) scalars -> (B,) contact logit."""

    def __init__(self, width: int = 16):
        super().__init__()
        w = width
        self.cnn = nn.Sequential(
            nn.Conv2d(3, w, 5, 2, 2), nn.GELU(), nn.Conv2d(w, 2 * w, 3, 2, 1), nn.GELU(),
            nn.Conv2d(2 * w, 2 * w, 3, 2, 1), nn.GELU(), nn.Conv2d(2 * w, 2 * w, 3, 2, 1), nn.GELU())
        self.head = nn.Sequential(nn.Linear(2 * w * 16 + 3, 64), nn.GELU(), nn.Linear(64, 1))

    def forward(self, img: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.cnn(img).flatten(1), scalars], 1))[:, 0]


@torch.no_grad()
def contact_probability(monitor: CollisionMonitor, bev: np.ndarray, v0_mps: np.ndarray, steer_rad: np.ndarray,
                        speed_norm: np.ndarray, geo: np.ndarray, wheelbase_m: np.ndarray,
                        model: RolloutModel) -> np.ndarray:
    """Monitor probability (B,) for one candidate action per sample."""
    poses = rollout_ego(v0_mps, steer_rad, speed_norm, wheelbase_m, model)
    img, sc = monitor_inputs(bev, footprint_corners(poses, geo), v0_mps, steer_rad, speed_norm)
    p = next(monitor.parameters())
    logit = monitor(torch.from_numpy(img).to(p), torch.from_numpy(sc).to(p))
    return torch.sigmoid(logit).double().cpu().numpy()


def override_actions(monitor: CollisionMonitor, bev: np.ndarray, v0_mps: np.ndarray, steer_rad: np.ndarray,
                     speed_norm: np.ndarray, confidence: np.ndarray, geo: np.ndarray, wheelbase_m: np.ndarray,
                     model: RolloutModel, p_contact: float = 0.5, min_confidence: float = 0.8):
    """Apply the override rule (module docstring). Returns steer, speed_norm, p_model, kind (B,) str
    in {"none", "steer", "slow", "brake"}."""
    steer_rad = np.asarray(steer_rad, np.float64)
    speed_norm = np.asarray(speed_norm, np.float64)
    p0 = contact_probability(monitor, bev, v0_mps, steer_rad, speed_norm, geo, wheelbase_m, model)
    kind = np.full(len(steer_rad), "none", dtype=object)
    has_map = np.asarray(bev).reshape(len(steer_rad), -1).any(axis=1)
    act = (p0 >= p_contact) & (np.asarray(confidence) < min_confidence) & has_map
    if not act.any():
        return steer_rad, speed_norm, p0, kind
    idx = np.nonzero(act)[0]
    cands = [(np.clip(steer_rad[idx] + o, -model.max_steer_rad, model.max_steer_rad), speed_norm[idx], "steer", abs(o))
             for o in STEER_OFFSETS_RAD] + [(steer_rad[idx], 0.5 * speed_norm[idx], "slow", 0.01)]
    sub = (bev[idx], np.asarray(v0_mps)[idx], geo[idx], np.asarray(wheelbase_m)[idx])
    probs = np.stack([contact_probability(monitor, sub[0], sub[1], s, u, sub[2], sub[3], model)
                      for s, u, _, _ in cands])              # (K, n)
    cost = probs + 1e-3 * np.array([c[3] for c in cands])[:, None]
    best = cost.argmin(0)
    out_s, out_u = steer_rad.copy(), speed_norm.copy()
    for n, i in enumerate(idx):
        k = best[n]
        if probs[k, n] < p_contact:
            out_s[i], out_u[i] = cands[k][0][n], cands[k][1][n]
            kind[i] = cands[k][2]
        else:
            out_u[i] = 0.0
            kind[i] = "brake"
    return out_s, out_u, p0, kind
