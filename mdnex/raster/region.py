"""Region rasters: an episode's vector map rasterised once, ego-centred BEV crops cut from it.

Region grid (episode-local metres, x east, y north): pixel (row r, column c) is centred at
``(x0_m + c * res, y0_m + r * res)``; rows grow with y. Each pixel is one uint16 word,
bit k = layer k of ``constants.BEV_LAYERS`` (see docs/raster.md for what each layer holds).

Crop grid (heading-up, ego-centred, always 256 x 256): pixel (row i, column j) is centred
at the ego-frame point ``x_fwd = (127 - i) * res``, ``y_left = (127 - j) * res``. Row 0 is
the far edge ahead, column 0 the ego's left edge, and the rear axle is the centre of pixel
(127, 127). This equals nuscenes-devkit ``get_map_mask(patch_angle=yaw_deg)`` after
``np.rot90(np.flipud(mask), 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd
import shapely

from mdnex import constants as C
from mdnex.format.bev import unpack_layers as unpack_words
from mdnex.geometry.se2 import to_local
from mdnex.raster.draw import SHIFT_BITS, draw_geometries, lane_chevrons
from mdnex.raster.polygon_set import CROP_CENTER_PX, PolygonSet

SIGNAL_BITS = {"red": "signal_red", "flashing_red": "signal_red",
               "yellow": "signal_yellow", "flashing_yellow": "signal_yellow",
               "green": "signal_green"}
"""Signal state -> BEV layer; ``unknown`` (or any other state) draws nothing."""

# map layer -> BEV layer it is drawn into
MAP_TO_BEV = {
    "drivable_area": "drivable_area",
    "lane_polygon": "lane_surface",
    "lane_centerline": "lane_centerline",
    "lane_connector": "lane_centerline",
    "lane_divider": "lane_divider",
    "road_edge": "road_edge",
    "road_divider": "road_edge",
    "crosswalk": "crosswalk",
    "walkway": "walkway",
    "stop_line": "stop_line",
    "stop_sign": "stop_sign",
}
PER_CROP_LAYERS = ("crosswalk", "walkway", "stop_line")
"""Thin polygon layers filled in each crop's own grid from their vertices (see polygon_set.py);
their line and point geometries still go into the region words."""
LINE_WIDTH_M = 0.2
"""Drawn width of line layers [m] (2 px at 0.1 m/px, as the nuScenes devkit draws them)."""
ROUTE_WIDTH_M = 1.0
POINT_RADIUS_M = 1.0
"""Stop signs (points) are drawn as discs of this radius [m]."""
SIGNAL_STOP_HALF_WIDTH_M = 1.75
SIGNAL_STOP_DEPTH_M = 0.6
"""A signalised stop line is a bar across its lane at the stop point: half width, depth [m]."""
_FORMAT = 2
_FILL_BATCH = 64
"""Poses per batched polygon fill in ``crops_words``."""
_READABLE_FORMATS = (1, 2)
"""Format 1 regions hold every layer in ``words`` and no polygon arrays."""


def _bit(name: str) -> int:
    return C.BEV_LAYERS.index(name)


@dataclass(frozen=True, eq=False)
class RegionRaster:
    """Bit-packed raster of one episode region.

    ``words``: (H, W) uint16, bit k = ``layers[k]``; ``signal_ids``: (H, W) uint16, 0 = no
    signalised stop line, i > 0 = ``signal_lane_ids[i - 1]``; ``x0_m, y0_m``: episode-local
    centre of pixel (0, 0) [m]; ``resolution_mpp`` [m/px]; ``polygons``: the
    ``PER_CROP_LAYERS`` polygons, filled per crop (None: none, or a format 1 region).
    """

    words: np.ndarray
    x0_m: float
    y0_m: float
    resolution_mpp: float
    layers: tuple[str, ...] = C.BEV_LAYERS
    signal_ids: np.ndarray | None = None
    signal_lane_ids: tuple[str, ...] = ()
    polygons: PolygonSet | None = None
    _lut_cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.words.ndim != 2 or self.words.dtype != np.uint16:
            raise ValueError(f"RegionRaster.words must be (H, W) uint16, got {self.words.shape} {self.words.dtype}")
        if not (np.isfinite(self.resolution_mpp) and self.resolution_mpp > 0):
            raise ValueError(f"RegionRaster.resolution_mpp must be positive, got {self.resolution_mpp}")
        if not (np.isfinite(self.x0_m) and np.isfinite(self.y0_m)):
            raise ValueError("RegionRaster origin must be finite")
        if len(self.layers) > 16:
            raise ValueError(f"at most 16 layers fit a uint16 word, got {len(self.layers)}")
        if self.signal_ids is not None:
            if self.signal_ids.shape != self.words.shape or self.signal_ids.dtype != np.uint16:
                raise ValueError("RegionRaster.signal_ids must be uint16 with the shape of words")
            if int(self.signal_ids.max(initial=0)) > len(self.signal_lane_ids):
                raise ValueError("RegionRaster.signal_ids refers to more lanes than signal_lane_ids holds")

    # --- geometry ---------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.words.shape

    def raster_from_ego_affine(self, x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
        """2x3 affine taking crop pixel coordinates (column j, row i, 1) to region pixel (c, r).

        With ``s, k = sin(yaw), cos(yaw)`` and ``u0, v0`` the ego's region pixel position:
        ``c = u0 + s*j - k*i + 127*(k - s)`` and ``r = v0 - k*j - s*i + 127*(s + k)``,
        i.e. crop pixel (i, j) samples the region at ego-frame (x, y) = ((127-i) res, (127-j) res).
        This is the matrix ``cv2.warpAffine(..., WARP_INVERSE_MAP)`` expects.
        """
        s, k = np.sin(yaw_rad), np.cos(yaw_rad)
        u0 = (x_m - self.x0_m) / self.resolution_mpp
        v0 = (y_m - self.y0_m) / self.resolution_mpp
        c0 = CROP_CENTER_PX
        return np.array([[s, -k, u0 + c0 * (k - s)],
                         [-k, -s, v0 + c0 * (s + k)]], dtype=np.float64)

    # --- crops ---------------------------------------------------------------------
    def crop_words(self, x_m: float, y_m: float, yaw_rad: float,
                   signal_states: dict[str, str] | None = None, layers: tuple[str, ...] | None = None) -> np.ndarray:
        """(256, 256) uint16 packed crop at an episode-local rear-axle pose [m, m, rad].

        ``layers``: when given, only these layers' bits are guaranteed (the per-crop polygon
        fill and the signal lookup are skipped when no requested layer needs them).
        """
        wanted = set(self.layers if layers is None else layers)
        out = self._warp_words(x_m, y_m, yaw_rad, signal_states if wanted & set(SIGNAL_BITS.values()) else None)
        if self.polygons is not None and wanted & set(PER_CROP_LAYERS):
            self.polygons.fill_crop(out, x_m, y_m, yaw_rad, self.resolution_mpp)
        return out

    def raster_from_ego_affines(self, x_m, y_m, yaw_rad) -> np.ndarray:
        """(N, 2, 3) float64: :meth:`raster_from_ego_affine` for N poses [m, m, rad], vectorised (equal bit for bit)."""
        x, y, yaw = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (x_m, y_m, yaw_rad))
        s, k = np.sin(yaw), np.cos(yaw)
        u0 = (x - self.x0_m) / self.resolution_mpp
        v0 = (y - self.y0_m) / self.resolution_mpp
        c0 = CROP_CENTER_PX
        m = np.empty((len(x), 2, 3), dtype=np.float64)
        m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = s, -k, u0 + c0 * (k - s)
        m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = -k, -s, v0 + c0 * (s + k)
        return m

    def _warp_words(self, x_m: float, y_m: float, yaw_rad: float, signal_states: dict[str, str] | None,
                    m: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """The region words (and lit signal bars) warped to one pose; no per-crop polygons.

        ``m``: the pose's 2x3 affine if already computed; ``out``: (256, 256) uint16 destination.
        """
        if m is None:
            m = self.raster_from_ego_affine(x_m, y_m, yaw_rad)
        size = (C.BEV_SIZE_PX, C.BEV_SIZE_PX)
        out = cv2.warpAffine(self.words, m, size, dst=out, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if signal_states and self.signal_ids is not None:
            lut = self._signal_lut(signal_states)
            if lut is not None:
                ids = cv2.warpAffine(self.signal_ids, m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                out |= lut[ids]
        return out

    def crop(self, x_m: float, y_m: float, yaw_rad: float,
             signal_states: dict[str, str] | None = None, layers: tuple[str, ...] | None = None) -> np.ndarray:
        """(C, 256, 256) uint8 {0, 1} heading-up crop at an episode-local pose [m, m, rad].

        C = all ``self.layers`` in order, or the ``layers`` given, in their order.
        """
        unknown = [name for name in layers or () if name not in self.layers]
        if unknown:
            raise ValueError(f"unknown BEV layer(s) {unknown}; this region has {list(self.layers)}")
        words = self.crop_words(x_m, y_m, yaw_rad, signal_states, layers)
        if layers is None:
            return unpack_words(words, len(self.layers))
        return unpack_words(words, bits=[self.layers.index(name) for name in layers])

    def crops_words(self, x_m, y_m, yaw_rad, signal_states_per_frame=None, out: np.ndarray | None = None
                    ) -> np.ndarray:
        """(N, 256, 256) uint16 packed crops at N poses [m, m, rad]; optional list of N signal-state dicts.

        Equal to N ``crop_words`` calls, bit for bit: the N affines are computed at once, each
        warp writes straight into ``out`` (given: (N, 256, 256) uint16), and the per-crop
        polygon fill runs batched.
        """
        x, y, yaw = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (x_m, y_m, yaw_rad))
        n = len(x)
        if signal_states_per_frame is not None and len(signal_states_per_frame) != n:
            raise ValueError(f"{len(signal_states_per_frame)} signal-state dicts for {n} poses")
        if out is None:
            out = np.empty((n, C.BEV_SIZE_PX, C.BEV_SIZE_PX), dtype=np.uint16)
        elif out.shape != (n, C.BEV_SIZE_PX, C.BEV_SIZE_PX) or out.dtype != np.uint16:
            raise ValueError(f"crops_words out must be ({n}, {C.BEV_SIZE_PX}, {C.BEV_SIZE_PX}) uint16")
        m = self.raster_from_ego_affines(x, y, yaw)
        for t in range(n):
            states = signal_states_per_frame[t] if signal_states_per_frame is not None else None
            self._warp_words(x[t], y[t], yaw[t], states, m[t], out[t])
        if self.polygons is not None:
            for a in range(0, n, _FILL_BATCH):  # bounded memory: (batch, vertices, 2) float64
                z = slice(a, a + _FILL_BATCH)
                self.polygons.fill_crops(out[z], x[z], y[z], yaw[z], self.resolution_mpp)
        return out

    def crops(self, x_m, y_m, yaw_rad, signal_states_per_frame=None, out: np.ndarray | None = None) -> np.ndarray:
        """(N, C, 256, 256) uint8 {0, 1} crops at N episode-local poses [m, m, rad], C = ``len(self.layers)``.

        ``out``: optional (N, C, 256, 256) uint8 destination (a view such as ``batch[k:k+1, :C]`` works).
        """
        words = self.crops_words(x_m, y_m, yaw_rad, signal_states_per_frame)
        n_layers = len(self.layers)
        if out is None:
            out = np.empty((len(words), n_layers, C.BEV_SIZE_PX, C.BEV_SIZE_PX), dtype=np.uint8)
        elif out.shape != (len(words), n_layers, C.BEV_SIZE_PX, C.BEV_SIZE_PX):
            raise ValueError(f"crops out must have shape {(len(words), n_layers, C.BEV_SIZE_PX, C.BEV_SIZE_PX)}")
        for t in range(len(words)):  # frame by frame: the packed crop stays in cache while it is unpacked
            unpack_words(words[t], n_layers, out=out[t])
        return out

    def _signal_lut(self, states: dict[str, str]) -> np.ndarray | None:
        key = tuple(sorted(states.items()))
        lut = self._lut_cache.get(key)
        if lut is None:
            lut = np.zeros(len(self.signal_lane_ids) + 1, dtype=np.uint16)
            index = {lane: i + 1 for i, lane in enumerate(self.signal_lane_ids)}
            for lane, state in states.items():
                layer = SIGNAL_BITS.get(state)
                if layer is not None and lane in index and layer in self.layers:
                    lut[index[lane]] = 1 << self.layers.index(layer)
            if len(self._lut_cache) > 256:
                self._lut_cache.clear()
            self._lut_cache[key] = lut
        return lut if lut.any() else None

    # --- storage -------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for ``region.npz`` (no pickled objects)."""
        d = {
            "format": np.array([_FORMAT], dtype=np.int32),
            "words": self.words,
            "origin_m": np.array([self.x0_m, self.y0_m], dtype=np.float64),
            "resolution_mpp": np.array([self.resolution_mpp], dtype=np.float64),
            "layers": np.array(self.layers, dtype=np.str_),
        }
        if self.signal_ids is not None:
            d["signal_ids"] = self.signal_ids
            d["signal_lane_ids"] = np.array(self.signal_lane_ids, dtype=np.str_)
        if self.polygons is not None:
            d.update(self.polygons.to_arrays())
        return d

    @classmethod
    def from_arrays(cls, d) -> RegionRaster:
        """Inverse of :meth:`to_arrays`; raises ValueError on a malformed dict."""
        try:
            fmt = int(np.asarray(d["format"])[0])
            if fmt not in _READABLE_FORMATS:
                raise ValueError(f"region raster format {fmt} is not supported (readable: {_READABLE_FORMATS})")
            origin = np.asarray(d["origin_m"], dtype=np.float64)
            sig = d["signal_ids"] if "signal_ids" in d else None
            lanes = tuple(str(s) for s in d["signal_lane_ids"]) if sig is not None else ()
            return cls(words=np.ascontiguousarray(d["words"]), x0_m=float(origin[0]), y0_m=float(origin[1]),
                       resolution_mpp=float(np.asarray(d["resolution_mpp"])[0]),
                       layers=tuple(str(s) for s in d["layers"]),
                       signal_ids=None if sig is None else np.ascontiguousarray(sig),
                       signal_lane_ids=lanes, polygons=PolygonSet.from_arrays(d))
        except KeyError as err:
            raise ValueError(f"region raster lacks the array {err}") from None


def crops_at(regions, x_m, y_m, yaw_rad, signal_states=None, out: np.ndarray | None = None) -> np.ndarray:
    """One crop per (region, pose): (N, C_max, 256, 256) uint8 {0, 1}, e.g. one simulator step of N episodes.

    ``regions``: N ``RegionRaster`` (one per episode); ``x_m, y_m, yaw_rad``: (N,) episode-local poses
    [m, m, rad]; ``signal_states``: N dicts (or None). Crop k fills ``out[k, :len(regions[k].layers)]``
    (``out``: (N, C, 256, 256) uint8, zeros elsewhere when allocated here), equal bit for bit to
    ``regions[k].crops(x[k], y[k], yaw[k], [signal_states[k]])[0]``.
    """
    x, y, yaw = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (x_m, y_m, yaw_rad))
    n = len(regions)
    if not (len(x) == len(y) == len(yaw) == n) or (signal_states is not None and len(signal_states) != n):
        raise ValueError(f"crops_at needs one pose (and signal-state dict) per region, got {n} regions")
    if out is None:
        c = max((len(r.layers) for r in regions), default=len(C.BEV_LAYERS))
        out = np.zeros((n, c, C.BEV_SIZE_PX, C.BEV_SIZE_PX), dtype=np.uint8)
    for k, region in enumerate(regions):
        states = [signal_states[k] or {}] if signal_states is not None else None
        region.crops(x[k:k + 1], y[k:k + 1], yaw[k:k + 1], states, out=out[k:k + 1, :len(region.layers)])
    return out


def draw_route_layer(layer: np.ndarray, route_xy: np.ndarray, x_m: float, y_m: float, yaw_rad: float,
                     resolution_mpp: float = C.BEV_RESOLUTION_MPP) -> None:
    """Draw a route polyline (R, 2) [m, episode-local] into one heading-up crop layer (256, 256) uint8.

    Same pixel convention as the crops (crop pixel (i, j) is ego-frame ((127-i) res, (127-j) res))
    and the same ``ROUTE_WIDTH_M`` line as the stored route layer; only the part within 40 m is drawn.
    """
    within = np.hypot(route_xy[:, 0] - x_m, route_xy[:, 1] - y_m) < 40.0
    if len(within) < 2:
        return
    # keep the segments that enter the window: each point's neighbours too (cyclic, as np.roll)
    near = within.copy()
    near[1:] |= within[:-1]
    near[0] |= within[-1]
    near[:-1] |= within[1:]
    near[-1] |= within[0]
    idx = np.flatnonzero(near)
    if len(idx) < 2:
        return
    ex, ey = to_local(route_xy[idx, 0], route_xy[idx, 1], x_m, y_m, yaw_rad)
    px = np.empty((len(idx), 2), dtype=np.float64)
    px[:, 0] = CROP_CENTER_PX - ey / resolution_mpp
    px[:, 1] = CROP_CENTER_PX - ex / resolution_mpp
    width = max(1, int(round(ROUTE_WIDTH_M / resolution_mpp)))
    # straight to cv2.polylines, as draw_geometries draws LineStrings: vertices with SHIFT_BITS fractional bits
    pts = np.round(px * float(1 << SHIFT_BITS)).astype(np.int32)
    runs = [r for r in np.split(pts, np.flatnonzero(np.diff(idx) > 1) + 1) if len(r) >= 2]
    if runs:
        cv2.polylines(layer, runs, False, 1, thickness=width, lineType=cv2.LINE_8, shift=SHIFT_BITS)


def _grid(bounds_m, resolution_mpp: float) -> tuple[float, float, int, int]:
    minx, miny, maxx, maxy = (float(b) for b in bounds_m)
    if not all(np.isfinite([minx, miny, maxx, maxy])) or maxx <= minx or maxy <= miny:
        raise ValueError(f"region bounds must be finite with min < max, got {bounds_m}")
    w = int(np.ceil((maxx - minx) / resolution_mpp)) + 1
    h = int(np.ceil((maxy - miny) / resolution_mpp)) + 1
    if w * h > 400_000_000:
        raise ValueError(f"region of {w} x {h} px is too large; rasterise episode regions, not cities")
    return minx, miny, w, h


def build_region(map_table: pd.DataFrame | None, bounds_m: tuple[float, float, float, float],
                 resolution_mpp: float = C.BEV_RESOLUTION_MPP, route_xy: np.ndarray | None = None,
                 signal_stops: pd.DataFrame | None = None) -> RegionRaster:
    """Rasterise an episode's vector map once.

    ``map_table``: MAP rows with a shapely ``geometry`` column (episode-local metres);
    ``bounds_m``: (minx, miny, maxx, maxy) of the region [m]; ``route_xy``: (N, 2) route
    polyline [m]; ``signal_stops``: rows (lane_id, stop_x_m, stop_y_m) of signalised stop
    points [m], drawn into the signal id map as bars across the lane.
    """
    if not (np.isfinite(resolution_mpp) and resolution_mpp > 0):
        raise ValueError(f"resolution_mpp must be positive, got {resolution_mpp}")
    x0, y0, w, h = _grid(bounds_m, resolution_mpp)
    words = np.zeros((h, w), dtype=np.uint16)
    scratch = np.zeros((h, w), dtype=np.uint8)

    def to_px(xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy, dtype=np.float64)[:, :2] - (x0, y0)) / resolution_mpp

    line_px = max(1, int(round(LINE_WIDTH_M / resolution_mpp)))
    groups: dict[str, list] = {}
    if map_table is not None and len(map_table):
        if "geometry" not in map_table.columns:
            raise ValueError("build_region needs a shapely 'geometry' column")
        layer_col = map_table["layer"].to_numpy()
        geoms = map_table["geometry"].to_numpy()
        for name in np.unique(layer_col):
            target = MAP_TO_BEV.get(str(name))
            if target is not None and target in C.BEV_LAYERS:
                groups.setdefault(target, []).extend(geoms[layer_col == name])
        if "drivable_area" not in groups and "lane_polygon" in set(layer_col):
            # sources without drivable-area polygons (Waymo) drive on their lane surfaces
            groups["drivable_area"] = list(geoms[layer_col == "lane_polygon"])
        centre = list(groups.get("lane_centerline", []))
        if centre:
            chev = lane_chevrons(centre)
            target = "lane_direction" if "lane_direction" in C.BEV_LAYERS else "lane_centerline"
            groups.setdefault(target, []).extend(chev)
    if route_xy is not None and len(route_xy) >= 2:
        groups["route"] = [shapely.linestrings(np.asarray(route_xy, dtype=np.float64)[:, :2])]

    widths = {"route": max(1, int(round(ROUTE_WIDTH_M / resolution_mpp)))}
    radius_px = max(1, int(round(POINT_RADIUS_M / resolution_mpp)))
    per_crop = {}
    for name in PER_CROP_LAYERS:
        geoms = np.asarray(groups.get(name, []), dtype=object)
        if len(geoms):
            is_poly = np.isin(shapely.get_type_id(geoms), (3, 6))
            per_crop[_bit(name)] = list(geoms[is_poly])
            groups[name] = list(geoms[~is_poly])
    for name, geoms in groups.items():
        if not geoms:
            continue
        scratch[:] = 0
        if draw_geometries(scratch, geoms, to_px, widths.get(name, line_px), radius_px, 1):
            np.bitwise_or(words, scratch.astype(np.uint16) << np.uint16(_bit(name)), out=words)

    sig_ids, sig_lanes = None, ()
    if signal_stops is not None and len(signal_stops):
        sig_ids, sig_lanes = _signal_id_map((h, w), signal_stops, map_table, to_px, resolution_mpp)
    polygons = PolygonSet.from_geometries(per_crop) if per_crop else None
    return RegionRaster(words=words, x0_m=x0, y0_m=y0, resolution_mpp=float(resolution_mpp),
                        signal_ids=sig_ids, signal_lane_ids=sig_lanes,
                        polygons=polygons if polygons is not None and len(polygons) else None)


def _lane_heading(lane_id: str, px: float, py: float, centerlines: dict) -> float | None:
    line = centerlines.get(lane_id)
    if line is None or line.is_empty or line.length <= 0:
        return None
    s = line.project(shapely.Point(px, py))
    a = line.interpolate(max(s - 0.5, 0.0))
    b = line.interpolate(min(s + 0.5, line.length))
    if a.equals(b):
        return None
    return float(np.arctan2(b.y - a.y, b.x - a.x))


def _signal_id_map(shape, stops: pd.DataFrame, map_table, to_px, res):
    """Per-pixel signalised-lane ids: bars across each lane at its stop point."""
    stops = stops.dropna(subset=["stop_x_m", "stop_y_m"]).drop_duplicates(subset=["lane_id"])
    centerlines = {}
    if map_table is not None and len(map_table):
        m = map_table[map_table["layer"].isin(["lane_centerline", "lane_connector"])]
        centerlines = dict(zip(m["element_id"].astype(str), m["geometry"]))
    ids = np.zeros(shape, dtype=np.uint16)
    lanes = []
    for lane, sx, sy in zip(stops["lane_id"].astype(str), stops["stop_x_m"], stops["stop_y_m"]):
        yaw = _lane_heading(lane, float(sx), float(sy), centerlines)
        if yaw is None:
            yaw = 0.0  # a lane without a centreline here: an east-facing bar, still on the stop point
        c, s = np.cos(yaw), np.sin(yaw)
        hw, d = SIGNAL_STOP_HALF_WIDTH_M, SIGNAL_STOP_DEPTH_M
        # bar corners: depth along the lane (behind the stop point), width across it
        local = np.array([[0, -hw], [0, hw], [-d, hw], [-d, -hw]])
        pts = np.column_stack([sx + c * local[:, 0] - s * local[:, 1], sy + s * local[:, 0] + c * local[:, 1]])
        lanes.append(lane)
        if len(lanes) >= 65535:
            break
        cv2.fillPoly(ids, [np.round(to_px(pts) * 16).astype(np.int32)], len(lanes), lineType=cv2.LINE_8, shift=4)
    return ids, tuple(lanes)
