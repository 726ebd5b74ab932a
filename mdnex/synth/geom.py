"""Polyline helpers for the procedural world. Points are (N, 2) float64 arrays in metres."""

from __future__ import annotations

import numpy as np


def arc_length(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length [m] at each vertex, (N,), starting at 0."""
    d = np.hypot(*np.diff(xy, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(d)])


def resample(xy: np.ndarray, step_m: float) -> np.ndarray:
    """Resample a polyline at a uniform arc-length spacing close to ``step_m`` (keeps both ends)."""
    s = arc_length(xy)
    n = max(2, int(np.ceil(s[-1] / step_m)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)


def tangents(xy: np.ndarray) -> np.ndarray:
    """Unit tangent per vertex (central differences), (N, 2)."""
    g = np.gradient(xy, axis=0)
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def headings(xy: np.ndarray) -> np.ndarray:
    """Tangent heading per vertex [rad], (N,)."""
    t = tangents(xy)
    return np.arctan2(t[:, 1], t[:, 0])


def offset(xy: np.ndarray, lateral_m: float) -> np.ndarray:
    """Polyline shifted sideways by ``lateral_m`` (positive = left of the travel direction)."""
    t = tangents(xy)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    return xy + lateral_m * n


def curvature(xy: np.ndarray) -> np.ndarray:
    """Signed curvature per vertex [1/m] (left positive), (N,)."""
    d1 = np.gradient(xy, axis=0)
    d2 = np.gradient(d1, axis=0)
    num = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    den = np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-12)
    return num / den


def bezier(p0, p1, p2, p3, n: int = 64) -> np.ndarray:
    """Cubic Bezier through control points (each (2,)), sampled at n parameter values."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    p0, p1, p2, p3 = (np.asarray(p, float) for p in (p0, p1, p2, p3))
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + t ** 3 * p3


def smooth(xy: np.ndarray, sigma_pts: float) -> np.ndarray:
    """Gaussian smoothing of an evenly sampled polyline, ends held fixed by reflection."""
    if sigma_pts <= 0 or len(xy) < 3:
        return xy.copy()
    r = int(3 * sigma_pts)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_pts) ** 2)
    k /= k.sum()
    # odd reflection about the end points keeps the end tangents straight
    head = 2 * xy[0] - xy[1:r + 1][::-1]
    tail = 2 * xy[-1] - xy[-r - 1:-1][::-1]
    ext = np.concatenate([head, xy, tail])
    out = np.stack([np.convolve(ext[:, 0], k, "valid"), np.convolve(ext[:, 1], k, "valid")], axis=1)
    return out


def interp_xy(s_query, s: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s_query`` along a polyline with vertex stations ``s``."""
    sq = np.asarray(s_query, float)
    return np.stack([np.interp(sq, s, xy[:, 0]), np.interp(sq, s, xy[:, 1])], axis=-1)


def band_polygon(xy: np.ndarray, left_m: float, right_m: float) -> np.ndarray:
    """Closed ring (M, 2) of the strip between lateral offsets ``right_m`` < ``left_m``."""
    return np.concatenate([offset(xy, right_m), offset(xy, left_m)[::-1]])
