"""Per-episode map rasters for the per-step rule tests, and their batched lookup.

Built once per episode from the vector map (episode-local metres). Grid: pixel (row r,
column c) is centred at ``(x0_m + c * res, y0_m + r * res)``. Layers:

* ``flags`` (H, W) uint8: bit 0 ``OFFROAD`` farther than the off-road distance from the
  drivable union, bit 1 ``OUTSIDE`` not on the drivable union (distance > 0);
* ``lane_bits`` (H, W) uint16: bit k set where some lane allows heading sector k;
  0xFFFF where no lane direction is judged (no lane, junction connectors);
* ``speed_limit_cmps`` (H, W) uint16: highest lane speed limit [cm/s], 0 where none.

Points outside the grid (the route's bounding box plus a margin that covers the off-route
corridor) are not judged: the stored map crop ends there too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from mdnex.geometry.se2 import wrap_angle
from mdnex.raster.draw import draw_geometries

DRIVABLE_LAYERS = ("drivable_area", "lane_polygon", "carpark_area", "driveway")
LANE_LAYERS = ("lane_centerline",)
JUNCTION_LAYERS = ("lane_connector",)
ALL_SECTORS = np.uint16(0xFFFF)
OFFROAD, OUTSIDE = np.uint8(1), np.uint8(2)
_SHIFT = 4


@dataclass(frozen=True, eq=False)
class MapRasters:
    """Rule rasters of one episode (see the module docstring)."""

    x0_m: float
    y0_m: float
    resolution_mpp: float
    flags: np.ndarray
    lane_bits: np.ndarray
    speed_limit_cmps: np.ndarray
    has_drivable: bool
    has_lanes: bool
    has_limits: bool

    def __post_init__(self) -> None:
        shape = self.flags.shape
        if (self.flags.dtype != np.uint8 or self.lane_bits.dtype != np.uint16
                or self.speed_limit_cmps.dtype != np.uint16):
            raise ValueError("MapRasters: flags uint8, lane_bits and speed_limit_cmps uint16 expected")
        for name in ("lane_bits", "speed_limit_cmps"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"MapRasters.{name} has shape {getattr(self, name).shape}, expected {shape}")
        if not self.resolution_mpp > 0:
            raise ValueError("MapRasters.resolution_mpp must be positive")

    @property
    def shape(self) -> tuple[int, int]:
        return self.flags.shape

    @property
    def offroad(self) -> np.ndarray:
        return (self.flags & OFFROAD) != 0

    @property
    def outside(self) -> np.ndarray:
        return (self.flags & OUTSIDE) != 0


def sector_of(yaw_rad, n_sectors: int) -> np.ndarray:
    """Heading sector index in [0, n): sector k spans [-pi + k w, -pi + (k+1) w), w = 2 pi / n."""
    w = 2.0 * np.pi / n_sectors
    return (np.floor((np.asarray(yaw_rad) + np.pi) / w).astype(np.int64)) % n_sectors


def compatible_mask(heading_rad: np.ndarray, n_sectors: int, compatible_rad: float) -> np.ndarray:
    """uint16 masks: bit k set when some heading of sector k is within ``compatible_rad`` of the lane heading.

    A sector counts as compatible when its centre is within compatible + half a sector, so
    quantisation never flags an ego heading that is within ``compatible_rad`` of the lane.
    """
    w = 2.0 * np.pi / n_sectors
    centres = -np.pi + (np.arange(n_sectors) + 0.5) * w
    d = np.abs(wrap_angle(np.asarray(heading_rad)[:, None] - centres[None]))
    ok = d <= compatible_rad + 0.5 * w + 1e-9
    return (ok.astype(np.uint32) << np.arange(n_sectors, dtype=np.uint32)).sum(axis=1).astype(np.uint16)


def _segments(lines) -> tuple[np.ndarray, np.ndarray]:
    """All consecutive vertex pairs of LineStrings: (S, 2, 2) metres and (S,) headings."""
    parts = shapely.get_parts(np.asarray(list(lines), dtype=object))
    parts = parts[np.isin(shapely.get_type_id(parts), (1, 2)) & ~shapely.is_empty(parts)]
    if not len(parts):
        return np.zeros((0, 2, 2)), np.zeros(0)
    xy, idx = shapely.get_coordinates(parts, return_index=True)
    same = idx[1:] == idx[:-1]
    seg = np.stack([xy[:-1][same], xy[1:][same]], axis=1)
    d = seg[:, 1] - seg[:, 0]
    keep = np.hypot(d[:, 0], d[:, 1]) > 1e-6
    seg, d = seg[keep], d[keep]
    return seg, np.arctan2(d[:, 1], d[:, 0])


def _draw_segments(canvas: np.ndarray, seg_px: np.ndarray, thickness_px: int) -> None:
    if len(seg_px):
        pts = np.round(seg_px * (1 << _SHIFT)).astype(np.int32)
        cv2.polylines(canvas, list(pts), False, 1, thickness=max(1, thickness_px), lineType=cv2.LINE_8,
                      shift=_SHIFT)


def build_map_rasters(map_df, bounds_m: tuple[float, float, float, float], cfg) -> MapRasters:
    """Rasterise the rule layers of one episode map.

    ``map_df``: MAP rows with a shapely ``geometry`` column (episode-local metres), or None;
    ``bounds_m``: (minx, miny, maxx, maxy) [m] the ego can reach; ``cfg``: MetricConfig.
    """
    res = float(cfg.raster_mpp)
    minx, miny, maxx, maxy = (float(b) for b in bounds_m)
    # cap the grid: long or fast episodes use a coarser raster rather than gigabytes
    while (maxx - minx) / res * (maxy - miny) / res > 25_000_000:
        res *= 2.0
    # pixel centres on multiples of the resolution: map edges at round coordinates fall between centres
    minx, miny = np.floor(minx / res) * res, np.floor(miny / res) * res
    w = int(np.ceil((maxx - minx) / res)) + 1
    h = int(np.ceil((maxy - miny) / res)) + 1

    def to_px(xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy, dtype=np.float64)[..., :2] - (minx, miny)) / res

    layers = np.asarray([], dtype=object) if map_df is None or not len(map_df) else map_df["layer"].to_numpy()
    geoms = np.asarray([], dtype=object) if map_df is None or not len(map_df) else map_df["geometry"].to_numpy()
    lanes = geoms[np.isin(layers, LANE_LAYERS)]
    junctions = geoms[np.isin(layers, JUNCTION_LAYERS)]
    lane_px = int(round(2.0 * cfg.lane_half_width_m / res))

    drivable = np.zeros((h, w), np.uint8)
    polys = geoms[np.isin(layers, DRIVABLE_LAYERS)]
    has_drivable = bool(draw_geometries(drivable, polys, to_px, 1, 1, 1)) if len(polys) else False
    if not np.any(layers == "drivable_area") and (len(lanes) or len(junctions)):
        # maps without drivable polygons (Waymo) drive on lanes of the declared half width
        lane_canvas = np.zeros_like(drivable)
        seg, _ = _segments(np.concatenate([lanes, junctions]))
        _draw_segments(lane_canvas, to_px(seg), lane_px)
        drivable |= lane_canvas
        has_drivable = has_drivable or bool(lane_canvas.any())
    flags = np.zeros((h, w), np.uint8)
    if has_drivable:
        # within the tolerance <=> a drivable pixel centre lies within a disc of that radius
        r = round(cfg.off_road_m / res, 6)
        ri = int(np.floor(r))
        yy, xx = np.mgrid[-ri:ri + 1, -ri:ri + 1]
        disc = (xx * xx + yy * yy <= r * r + 1e-9).astype(np.uint8)
        near = cv2.dilate(drivable, disc)
        flags[near == 0] |= OFFROAD
        flags[drivable == 0] |= OUTSIDE

    bits = np.zeros((h, w), np.uint16)
    scratch = np.zeros((h, w), np.uint8)
    seg, heading = _segments(lanes)
    has_lanes = len(seg) > 0
    if has_lanes:
        masks = compatible_mask(heading, cfg.heading_sectors, cfg.compatible_rad)
        seg_px = to_px(seg)
        for m in np.unique(masks):
            scratch[:] = 0
            _draw_segments(scratch, seg_px[masks == m], lane_px)
            bits[scratch.astype(bool)] |= m
    jseg, _ = _segments(junctions)
    if len(jseg):
        scratch[:] = 0
        _draw_segments(scratch, to_px(jseg), lane_px)
        bits[scratch.astype(bool)] = ALL_SECTORS
    bits[bits == 0] = ALL_SECTORS

    limit = np.zeros((h, w), np.uint16)
    has_limits = False
    if map_df is not None and len(map_df) and "speed_limit_mps" in map_df.columns:
        lim = np.asarray(map_df["speed_limit_mps"].to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64)
        is_lane = np.isin(layers, LANE_LAYERS + JUNCTION_LAYERS) & np.isfinite(lim) & (lim > 0)
        for v in np.unique(lim[is_lane]):
            lseg, _ = _segments(geoms[is_lane & (lim == v)])
            scratch[:] = 0
            _draw_segments(scratch, to_px(lseg), lane_px)
            np.maximum(limit, scratch.astype(np.uint16) * np.uint16(min(round(v * 100), 65535)), out=limit)
            has_limits = True
    return MapRasters(x0_m=minx, y0_m=miny, resolution_mpp=res, flags=flags, lane_bits=bits,
                      speed_limit_cmps=limit, has_drivable=has_drivable, has_lanes=has_lanes,
                      has_limits=has_limits)


class MapBatch:
    """Several episodes' rasters concatenated so one gather answers all episodes of a step."""

    def __init__(self, rasters: list[MapRasters]):
        self.n = len(rasters)
        sizes = np.array([r.shape[0] * r.shape[1] for r in rasters], dtype=np.int64)
        self.offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.h = np.array([r.shape[0] for r in rasters], dtype=np.int64)
        self.w = np.array([r.shape[1] for r in rasters], dtype=np.int64)
        self.x0 = np.array([r.x0_m for r in rasters])
        self.y0 = np.array([r.y0_m for r in rasters])
        self.res = np.array([r.resolution_mpp for r in rasters])
        total = int(sizes.sum())
        # one sentinel cell at the end answers every out-of-grid lookup: not judged. One concatenation
        # per layer (a single pass over the rasters, no pre-filled buffer)
        self.flags = np.concatenate([r.flags.ravel() for r in rasters] + [np.zeros(1, np.uint8)])
        self.lane_bits = np.concatenate([r.lane_bits.ravel() for r in rasters] + [np.full(1, ALL_SECTORS, np.uint16)])
        self.speed_limit = np.concatenate([r.speed_limit_cmps.ravel() for r in rasters] + [np.zeros(1, np.uint16)])
        self._sentinel = total

    def index(self, b: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat cell index of points (x, y) [m] of episodes ``b`` (same shapes); the sentinel off the grid."""
        c = np.floor((x - self.x0[b]) / self.res[b] + 0.5).astype(np.int64)
        r = np.floor((y - self.y0[b]) / self.res[b] + 0.5).astype(np.int64)
        inside = (c >= 0) & (r >= 0) & (c < self.w[b]) & (r < self.h[b])
        return np.where(inside, self.offset[b] + r * self.w[b] + c, self._sentinel)

    def index_rows(self, rows: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`index` of points (k, m) [m] of episodes ``rows`` (k,), m points per episode (same arithmetic)."""
        x0, y0, res, w = self.x0[rows, None], self.y0[rows, None], self.res[rows, None], self.w[rows, None]
        c = np.floor((x - x0) / res + 0.5).astype(np.int64)
        r = np.floor((y - y0) / res + 0.5).astype(np.int64)
        inside = (c >= 0) & (r >= 0) & (c < w) & (r < self.h[rows, None])
        return np.where(inside, self.offset[rows, None] + r * w + c, self._sentinel)

    def offroad_at(self, b, x, y) -> np.ndarray:
        return (self.flags[self.index(b, x, y)] & OFFROAD) != 0

    def outside_at(self, b, x, y) -> np.ndarray:
        return (self.flags[self.index(b, x, y)] & OUTSIDE) != 0

    def lane_bits_at(self, b, x, y) -> np.ndarray:
        return self.lane_bits[self.index(b, x, y)]

    def speed_limit_at(self, b, x, y) -> np.ndarray:
        """Lane speed limit [m/s] at the points, 0 where none."""
        return self.speed_limit[self.index(b, x, y)] * 0.01
