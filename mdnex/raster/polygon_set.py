"""Thin polygon layers kept as vertices and filled per crop.

Crosswalks, walkways and stop lines are a few pixels across. Rasterising them once into the
region grid and then resampling that grid onto a rotated crop moves each edge twice, by up
to a pixel in all (0.87 IoU against nuscenes-devkit on 0.5 m stop lines). So these layers
keep their episode-local vertices, and every crop fills them in its own grid, with vertices
rounded to whole crop pixels and OpenCV's boundary-inclusive fill, as the devkit's
``get_map_mask`` does. Polygons whose pixel bounding box misses the crop are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import shapely

CROP_CENTER_PX = 127
"""Index of the crop pixel whose centre is the ego rear axle (row and column)."""
PATCH_PX = (-1.0, 2.0 * CROP_CENTER_PX + 2.0)
"""Clip box of the per-crop fill in crop pixel coordinates (column and row): one pixel
outside the crop on every side. The devkit clips each polygon to its patch, whose edges
are at -1 and 255 here; 256 keeps every clipped piece off the crop."""


@dataclass(frozen=True, eq=False)
class PolygonSet:
    """Polygons of some BEV layers, as flat vertex arrays.

    ``xy_m``: (V, 2) float64 episode-local vertices [m]; ``ring_start``: (R + 1,) int64
    offsets of each ring in ``xy_m``; ``polygon_start``: (P + 1,) int64 offsets of each
    polygon's rings (exterior first, then holes); ``bit``: (P,) uint8 layer bit of each polygon.
    """

    xy_m: np.ndarray
    ring_start: np.ndarray
    polygon_start: np.ndarray
    bit: np.ndarray

    def __post_init__(self) -> None:
        if self.xy_m.ndim != 2 or self.xy_m.shape[1] != 2 or not np.isfinite(self.xy_m).all():
            raise ValueError("PolygonSet.xy_m must be finite (V, 2)")
        n_rings, n_polys = len(self.ring_start) - 1, len(self.polygon_start) - 1
        if n_rings < 0 or n_polys < 0 or len(self.bit) != n_polys:
            raise ValueError("PolygonSet offsets and bits disagree")
        if self.ring_start[-1] != len(self.xy_m) or self.polygon_start[-1] != n_rings:
            raise ValueError("PolygonSet offsets do not end at the array lengths")
        if np.any(np.diff(self.ring_start) < 3) or np.any(np.diff(self.polygon_start) < 1):
            raise ValueError("PolygonSet holds a ring of fewer than 3 vertices or a polygon without rings")
        if n_polys and int(self.bit.max()) >= 16:
            raise ValueError("PolygonSet layer bits must be < 16")
        if n_polys and np.any(np.diff(self.bit.astype(np.int16)) < 0):
            raise ValueError("PolygonSet polygons must be sorted by layer bit")
        first_vertex = self.ring_start[self.polygon_start[:-1]]
        ring_slices = [list(zip(self.ring_start[a:b].tolist(), self.ring_start[a + 1:b + 1].tolist()))
                       for a, b in zip(self.polygon_start[:-1], self.polygon_start[1:])]
        object.__setattr__(self, "_first_vertex", first_vertex)
        object.__setattr__(self, "_xy_m_cv", np.ascontiguousarray(self.xy_m).reshape(-1, 1, 2))
        object.__setattr__(self, "_ring_slices", ring_slices)

    def __len__(self) -> int:
        return len(self.bit)

    @classmethod
    def from_geometries(cls, geoms_by_bit: dict[int, list]) -> PolygonSet:
        """Polygons (and multipolygons) per layer bit, episode-local metres; other types are ignored."""
        xy, ring_start, poly_start, bits = [], [0], [0], []
        for bit, geoms in sorted(geoms_by_bit.items()):
            parts = shapely.get_parts(np.asarray([g for g in geoms if g is not None], dtype=object))
            parts = parts[(shapely.get_type_id(parts) == 3) & ~shapely.is_empty(parts)] if len(parts) else parts
            for poly in parts:
                rings = [poly.exterior, *poly.interiors]
                for ring in rings:
                    pts = shapely.get_coordinates(ring)[:-1]  # the closing vertex is implied
                    xy.append(pts)
                    ring_start.append(ring_start[-1] + len(pts))
                poly_start.append(poly_start[-1] + len(rings))
                bits.append(bit)
        xy_m = np.concatenate(xy) if xy else np.zeros((0, 2))
        return cls(xy_m=xy_m.astype(np.float64), ring_start=np.asarray(ring_start, np.int64),
                   polygon_start=np.asarray(poly_start, np.int64), bit=np.asarray(bits, np.uint8))

    def fill_crop(self, out: np.ndarray, x_m: float, y_m: float, yaw_rad: float, resolution_mpp: float) -> None:
        """OR the polygons into ``out`` (256, 256) uint16 crop words at an episode-local pose [m, m, rad]."""
        self.fill_crops(out[None], np.array([x_m]), np.array([y_m]), np.array([yaw_rad]), resolution_mpp)

    def fill_crops(self, out: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray,
                   resolution_mpp: float) -> None:
        """OR the polygons into ``out`` (N, 256, 256) uint16 crop words at N episode-local poses [m, m, rad].

        Transform, culling and clipping run vectorised over all poses; only the fills loop.
        """
        if not len(self) or not len(x_m):
            return
        size = out.shape[-1]
        c, s = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
        k = 1.0 / resolution_mpp
        dx, dy = self.xy_m[None, :, 0] - np.asarray(x_m)[:, None], self.xy_m[None, :, 1] - np.asarray(y_m)[:, None]
        # crop pixel (i, j) is centred at ego-frame ((127 - i) res, (127 - j) res), so vertex
        # (x, y) lands at column 127 + (s dx - c dy) / res, row 127 - (c dx + s dy) / res
        xy = np.empty(dx.shape + (2,))
        xy[..., 0] = CROP_CENTER_PX + (s * dx - c * dy) * k
        xy[..., 1] = CROP_CENTER_PX - (c * dx + s * dy) * k
        lo = np.minimum.reduceat(xy, self._first_vertex, axis=1)             # (N, P, 2)
        hi = np.maximum.reduceat(xy, self._first_vertex, axis=1)
        a, b = PATCH_PX
        lo_c, lo_r, hi_c, hi_r = lo[..., 0], lo[..., 1], hi[..., 0], hi[..., 1]   # (N, P) each
        visible = (hi_c >= a) & (hi_r >= a) & (lo_c <= b) & (lo_r <= b)
        crossing = visible & ((lo_c < a) | (lo_r < a) | (hi_c > b) | (hi_r > b))
        # the devkit rounds vertices to whole pixels, then fills (edges included)
        px = np.rint(xy).astype(np.int32)
        pairs = [tuple(q) for q in np.argwhere(crossing).tolist()]
        clipped = _clip_to_patch(xy, [(n, self._ring_slices[p]) for n, p in pairs])
        clipped = {q: clipped[job] for job, q in enumerate(pairs)}
        window_lo = np.clip(np.floor(lo), 0, size - 1).astype(np.int32)
        window_hi = np.clip(np.ceil(hi), 0, size - 1).astype(np.int32) + 1
        scratch = np.zeros((size, size), dtype=np.uint16)
        for n in np.flatnonzero(visible.any(1)).tolist():
            shown = np.flatnonzero(visible[n])
            bits = self.bit[shown].tolist()
            wlo, whi = window_lo[n, shown].tolist(), window_hi[n, shown].tolist()
            col0 = row0 = size
            col1 = row1 = 0
            for m, p in enumerate(shown.tolist()):  # polygons are sorted by bit
                rings = clipped.get((n, p))
                if rings is None:
                    rings = [px[n, i:j] for i, j in self._ring_slices[p]]
                if rings:
                    cv2.fillPoly(scratch, rings, 1 << bits[m])
                    col0, row0 = min(col0, wlo[m][0]), min(row0, wlo[m][1])
                    col1, row1 = max(col1, whi[m][0]), max(row1, whi[m][1])
                if (m + 1 < len(bits) and bits[m + 1] == bits[m]) or col1 == 0:
                    continue
                # last polygon of this layer: OR its window into the crop, clear the scratch
                drawn = scratch[row0:row1, col0:col1]
                window = out[n, row0:row1, col0:col1]
                np.bitwise_or(window, drawn, out=window)
                drawn[:] = 0
                col0 = row0 = size
                col1 = row1 = 0

    def to_arrays(self, prefix: str = "polygon_") -> dict[str, np.ndarray]:
        """Plain arrays for ``region.npz``, keys ``{prefix}xy_m``, ``ring_start``, ``start``, ``bit``."""
        return {f"{prefix}xy_m": self.xy_m, f"{prefix}ring_start": self.ring_start,
                f"{prefix}start": self.polygon_start, f"{prefix}bit": self.bit}

    @classmethod
    def from_arrays(cls, d, prefix: str = "polygon_") -> PolygonSet | None:
        """Inverse of :meth:`to_arrays`; None when ``d`` holds no polygon arrays."""
        if f"{prefix}xy_m" not in d:
            return None
        return cls(xy_m=np.asarray(d[f"{prefix}xy_m"], np.float64).reshape(-1, 2),
                   ring_start=np.asarray(d[f"{prefix}ring_start"], np.int64),
                   polygon_start=np.asarray(d[f"{prefix}start"], np.int64),
                   bit=np.asarray(d[f"{prefix}bit"], np.uint8))


def _clip_to_patch(xy: np.ndarray, jobs: list[tuple[int, list[tuple[int, int]]]]) -> dict:
    """Rounded int32 rings of polygons that cross ``PATCH_PX``, with the devkit's clip points.

    ``xy``: (N, V, 2) crop pixel coordinates of every vertex at N poses; ``jobs``: per polygon
    to clip, (pose, its rings as (start, stop) vertex rows). Returns {job index: rings}. The
    devkit clips each polygon to its patch and then rounds the vertices, so an edge that
    leaves the crop ends, on screen, at the rounded point where it crosses the box. Inserting
    those crossing points into the edges (vectorised over all rings of all poses) gives the
    same fill on the crop: every piece beyond a crossing lies outside the box, off the crop.
    """
    if not jobs:
        return {}
    a, b = PATCH_PX
    spans = [(job, n, i, j) for job, (n, rings) in enumerate(jobs) for i, j in rings]
    lengths = np.array([j - i for _, _, i, j in spans])
    pose = np.repeat([n for _, n, _, _ in spans], lengths)
    vertex = np.concatenate([np.arange(i, j) for _, _, i, j in spans])
    p0 = xy[pose, vertex]
    # A vertex beyond the box whose neighbours lie in the same one of the 8 zones around it
    # only bends the outline inside that (convex, off-crop) zone: dropping it changes no
    # crossing count on any crop row, so the fill is the same. Long walkways lose most vertices.
    zone = (p0[:, 0] < a) + 2 * (p0[:, 0] > b) + 3 * (p0[:, 1] < a) + 6 * (p0[:, 1] > b)
    nxt, prv = _ring_neighbours(lengths)
    keep = (zone == 0) | (zone != zone[prv]) | (zone != zone[nxt])
    ring_of = np.repeat(np.arange(len(spans)), lengths)[keep]
    p0 = p0[keep]
    lengths = np.bincount(ring_of, minlength=len(spans))
    ends = np.cumsum(lengths)
    nxt = np.arange(1, len(p0) + 1)
    full = lengths > 0
    nxt[ends[full] - 1] = (ends - lengths)[full]  # each ring closes on its first vertex
    d = p0[nxt] - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (np.array([a, b, a, b]) - p0[:, [0, 0, 1, 1]]) / d[:, [0, 0, 1, 1]]
    crossed = (t > 0) & (t < 1)
    t[~crossed] = np.inf
    several = np.flatnonzero(crossed.sum(1) > 1)   # crossings along one edge, in order (rare)
    if len(several):
        t[several] = np.sort(t[several], axis=1)
        crossed[several] = np.isfinite(t[several])
    pts = np.concatenate([p0[:, None, :], p0[:, None, :] + np.where(crossed, t, 0)[:, :, None] * d[:, None, :]],
                         axis=1)                        # (M, 5, 2): each vertex, then its edge's crossings
    keep = np.column_stack([np.ones(len(p0), bool), crossed])
    pts = np.rint(pts[keep]).astype(np.int32)
    stops = np.concatenate([[0], np.cumsum(keep.sum(1))])[ends].tolist()
    out: dict = {job: [] for job in range(len(jobs))}
    for (job, _, _, _), i, j in zip(spans, [0, *stops[:-1]], stops):
        if j > i:  # a ring wholly inside one outside zone is gone
            out[job].append(pts[i:j])
    return out


def _ring_neighbours(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Next and previous vertex of every vertex of consecutive closed rings of ``lengths`` vertices."""
    idx = np.arange(int(lengths.sum()))
    ends = np.cumsum(lengths)
    starts = ends - lengths
    nxt, prv = idx + 1, idx - 1
    full = lengths > 0
    nxt[ends[full] - 1] = starts[full]
    prv[starts[full]] = ends[full] - 1
    return nxt, prv
