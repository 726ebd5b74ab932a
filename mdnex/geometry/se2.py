"""SE(2) helpers. Angles in radians, counter-clockwise from +x; arrays broadcast."""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def to_local(x, y, ox, oy, oyaw):
    """Express world points (x, y) in the frame at pose (ox, oy, oyaw). Returns (xl, yl)."""
    dx, dy = np.asarray(x) - ox, np.asarray(y) - oy
    c, s = np.cos(oyaw), np.sin(oyaw)
    return c * dx + s * dy, -s * dx + c * dy


def from_local(xl, yl, ox, oy, oyaw):
    """Inverse of :func:`to_local`: frame points (xl, yl) at pose (ox, oy, oyaw) to world."""
    c, s = np.cos(oyaw), np.sin(oyaw)
    xl, yl = np.asarray(xl), np.asarray(yl)
    return ox + c * xl - s * yl, oy + s * xl + c * yl


def yaw_from_quaternion(q) -> np.ndarray:
    """Yaw [rad] of quaternions given as (..., 4) in (w, x, y, z) order (nuScenes/pyquaternion)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw) -> np.ndarray:
    """(w, x, y, z) quaternions of pure rotations about +z; shape (..., 4)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=-1)
