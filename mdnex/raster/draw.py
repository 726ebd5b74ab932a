"""Drawing shapely geometries into binary OpenCV canvases, and lane-direction chevrons.

Canvas convention: pixel (row r, column c) is centred at integer coordinate (c, r), as in
OpenCV; vertices are drawn with 4 fractional bits (1/16 px) so nothing is snapped to the grid.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import cv2
import numpy as np
import shapely

SHIFT_BITS = 4
_SCALE = float(1 << SHIFT_BITS)

CHEVRON_SPACING_M = 4.0
CHEVRON_LENGTH_M = 1.0
CHEVRON_HALF_WIDTH_M = 0.6
"""Lane direction marks: a 'V' every 4 m along each centreline, apex ahead (travel direction),
arms 1.0 m back and 0.6 m to either side."""

_POLY = {"Polygon", "MultiPolygon"}
_LINE = {"LineString", "MultiLineString", "LinearRing"}


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * _SCALE).astype(np.int32)


def draw_geometries(canvas: np.ndarray, geoms: Iterable, to_px: Callable[[np.ndarray], np.ndarray],
                    line_px: int, radius_px: int, value: int = 1) -> bool:
    """Draw shapely geometries into ``canvas`` (H, W) uint8 in place; returns whether any was drawn.

    Polygons are filled (holes left empty, each polygon on its own so overlaps stay filled),
    lines drawn ``line_px`` thick, points as discs of ``radius_px``. ``to_px`` maps (K, 2)
    metres to (K, 2) canvas pixel coordinates (column, row).
    """
    parts = shapely.get_parts(np.asarray([g for g in geoms if g is not None], dtype=object))
    if len(parts) == 0:
        return False
    parts = parts[~shapely.is_empty(parts)]
    kinds = shapely.get_type_id(parts)
    drew = False
    polys = parts[kinds == 3]
    if len(polys):
        rings, ring_owner = shapely.get_rings(polys, return_index=True)
        coords, idx = shapely.get_coordinates(rings, return_index=True)
        pts = _fixed(to_px(coords))
        splits = np.flatnonzero(np.diff(idx)) + 1
        ring_pts = np.split(pts, splits)
        start = 0
        bounds = np.flatnonzero(np.diff(ring_owner)) + 1
        for stop in list(bounds) + [len(ring_pts)]:
            cv2.fillPoly(canvas, ring_pts[start:stop], value, lineType=cv2.LINE_8, shift=SHIFT_BITS)
            start = stop
        drew = True
    lines = parts[(kinds == 1) | (kinds == 2)]
    if len(lines):
        coords, idx = shapely.get_coordinates(lines, return_index=True)
        pts = _fixed(to_px(coords))
        segs = [p for p in np.split(pts, np.flatnonzero(np.diff(idx)) + 1) if len(p) >= 2]
        if segs:
            cv2.polylines(canvas, segs, False, value, thickness=int(line_px), lineType=cv2.LINE_8,
                          shift=SHIFT_BITS)
            drew = True
    points = parts[kinds == 0]
    if len(points):
        pts = _fixed(to_px(shapely.get_coordinates(points)))
        for p in pts:
            cv2.circle(canvas, (int(p[0]), int(p[1])), int(radius_px) << SHIFT_BITS, value, thickness=-1,
                       lineType=cv2.LINE_8, shift=SHIFT_BITS)
        drew = True
    return drew


def lane_chevrons(centerlines: list, spacing_m: float = CHEVRON_SPACING_M,
                  length_m: float = CHEVRON_LENGTH_M, half_width_m: float = CHEVRON_HALF_WIDTH_M) -> list:
    """Direction chevrons ('V' LineStrings, apex in the travel direction) along centrelines [m]."""
    lines = shapely.get_parts(np.asarray(centerlines, dtype=object))
    lines = lines[np.isin(shapely.get_type_id(lines), (1, 2)) & ~shapely.is_empty(lines)]
    if not len(lines):
        return []
    lengths = shapely.length(lines)
    counts = np.maximum(np.floor((lengths - 0.5 * spacing_m) / spacing_m).astype(int) + 1, 0)
    counts[lengths < 1.5 * length_m] = 0
    owner = np.repeat(np.arange(len(lines)), counts)
    if not len(owner):
        return []
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = np.arange(len(owner)) - np.repeat(first, counts)
    s = 0.5 * spacing_m + k * spacing_m
    s = np.minimum(s, lengths[owner] - 0.25 * length_m)
    tip = shapely.get_coordinates(shapely.line_interpolate_point(lines[owner], s))
    back = shapely.get_coordinates(shapely.line_interpolate_point(lines[owner], np.maximum(s - length_m, 0.0)))
    d = tip - back
    norm = np.hypot(d[:, 0], d[:, 1])
    ok = norm > 1e-6
    d = d[ok] / norm[ok, None]
    tip = tip[ok]
    n = np.column_stack([-d[:, 1], d[:, 0]])
    left = tip - length_m * d + half_width_m * n
    right = tip - length_m * d - half_width_m * n
    v = np.stack([left, tip, right], axis=1)
    return list(shapely.linestrings(v))
