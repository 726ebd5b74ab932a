"""Oriented-box geometry: corners and the separating-axis overlap test, vectorised.

Boxes are (centre x [m], centre y [m], yaw [rad], length [m], width [m]) in one planar
frame; length runs along the yaw direction. All functions broadcast their inputs.
"""

from __future__ import annotations

import numpy as np


def box_corners(cx, cy, yaw, length, width) -> np.ndarray:
    """Corners (..., 4, 2) [m]: front-left, front-right, rear-right, rear-left."""
    cx, cy, yaw, length, width = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                                       for a in (cx, cy, yaw, length, width)))
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    fx, fy = (np.array([1.0, 1.0, -1.0, -1.0]), np.array([1.0, -1.0, -1.0, 1.0]))
    lx = hl[..., None] * fx
    ly = hw[..., None] * fy
    x = cx[..., None] + c[..., None] * lx - s[..., None] * ly
    y = cy[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([x, y], axis=-1)


def obb_overlap(ax, ay, ayaw, alen, awid, bx, by, byaw, blen, bwid) -> np.ndarray:
    """Separating-axis overlap of box pairs (broadcast), in float32 with closed intervals.

    Two boxes overlap unless one of the four box axes separates their projections
    strictly; touching boxes (shared edge or corner) count as overlapping.
    """
    f = np.float32
    dx = np.asarray(bx, f) - np.asarray(ax, f)
    dy = np.asarray(by, f) - np.asarray(ay, f)
    ayaw = np.asarray(ayaw, f)
    byaw = np.asarray(byaw, f)
    ca, sa = np.cos(ayaw), np.sin(ayaw)
    cb, sb = np.cos(byaw), np.sin(byaw)
    hla, hwa = f(0.5) * np.asarray(alen, f), f(0.5) * np.asarray(awid, f)
    hlb, hwb = f(0.5) * np.asarray(blen, f), f(0.5) * np.asarray(bwid, f)
    # |cos|, |sin| of the relative yaw, from the axis dot products
    c = np.abs(ca * cb + sa * sb)
    s = np.abs(ca * sb - sa * cb)
    sep = np.abs(dx * ca + dy * sa) > hla + hlb * c + hwb * s
    sep |= np.abs(-dx * sa + dy * ca) > hwa + hlb * s + hwb * c
    sep |= np.abs(dx * cb + dy * sb) > hlb + hla * c + hwa * s
    sep |= np.abs(-dx * sb + dy * cb) > hwb + hla * s + hwa * c
    return ~sep


def front_edge_box(cx, cy, yaw, length, width):
    """The front edge of boxes as zero-length boxes (cx, cy, yaw, 0, width) for :func:`obb_overlap`."""
    c, s = np.cos(yaw), np.sin(yaw)
    half = 0.5 * np.asarray(length, dtype=np.float64)
    return cx + c * half, cy + s * half, yaw, np.zeros_like(half), width


def rear_axle_to_box(x, y, yaw, rear_axle_to_center_m):
    """Box centre of vehicles whose pose is the rear-axle centre. Returns (cx, cy)."""
    return x + np.cos(yaw) * rear_axle_to_center_m, y + np.sin(yaw) * rear_axle_to_center_m
