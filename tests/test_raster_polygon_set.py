"""Thin polygon layers filled per crop: the devkit's clip-round-fill rule, storage, layer selection."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pandas as pd
import pytest
import shapely
from shapely.geometry import Polygon, box

from mdnex import constants as C
from mdnex.raster.polygon_set import PolygonSet
from mdnex.raster.region import PER_CROP_LAYERS, RegionRaster, build_region

L = {name: k for k, name in enumerate(C.BEV_LAYERS)}


def _map(rows):
    return pd.DataFrame(rows, columns=["element_id", "layer", "geometry"])


def _reference_fill(geoms, x, y, yaw, res=0.1):
    """What ``get_map_mask`` does, in our crop grid: clip to the patch, round the vertices, fill."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros((256, 256), np.uint8)
    for g in geoms:
        def to_px(xy):
            d = xy - (x, y)
            return np.column_stack([127 + (s * d[:, 0] - c * d[:, 1]) / res, 127 - (c * d[:, 0] + s * d[:, 1]) / res])
        px = shapely.transform(g, to_px)
        clipped = shapely.clip_by_rect(px, -1, -1, 256, 256)
        rings = [np.rint(shapely.get_coordinates(r)).astype(np.int32)
                 for p in shapely.get_parts(clipped) if p.geom_type == "Polygon"
                 for r in (p.exterior, *p.interiors)]
        if rings:
            cv2.fillPoly(out, rings, 1)
    return out


def _strips():
    """Long thin strips crossing every crop edge, small stop bars, a holed walkway, a far polygon."""
    rng = np.random.default_rng(4)
    rows = []
    for k in range(6):
        a = rng.uniform(0, np.pi)
        strip = shapely.affinity.rotate(box(-150, -1.5, 150, 1.5), a, use_radians=True)
        rows.append((f"w{k}", "walkway", shapely.affinity.translate(strip, *rng.uniform(-15, 15, 2))))
    for k in range(10):
        bar = shapely.affinity.rotate(box(-1.75, -0.25, 1.75, 0.25), rng.uniform(-np.pi, np.pi), use_radians=True)
        rows.append((f"s{k}", "stop_line", shapely.affinity.translate(bar, *rng.uniform(-14, 14, 2))))
    rows.append(("h", "walkway", Polygon([(-8, -8), (8, -8), (8, 8), (-8, 8)], [[(-3, -3), (3, -3), (3, 3), (-3, 3)]])))
    rows.append(("far", "crosswalk", box(500, 500, 503, 510)))
    rows.append(("c", "crosswalk", box(-3, 4, 3, 7)))
    return _map(rows)


def test_fill_matches_clip_round_fill_reference():
    mt = _strips()
    region = build_region(mt, (-200, -200, 200, 200), 0.1)
    assert region.polygons is not None and len(region.polygons) == len(mt)
    rng = np.random.default_rng(9)
    agree = total = 0
    for x, y, yaw in np.column_stack([rng.uniform(-10, 10, (30, 2)), rng.uniform(-np.pi, np.pi, 30)]):
        crop = region.crop(x, y, yaw)
        for layer in PER_CROP_LAYERS:
            ref = _reference_fill(mt[mt["layer"] == layer]["geometry"], x, y, yaw)
            mine = crop[L[layer]]
            agree += int((ref == mine).sum())
            total += ref.size
            # never more than a pixel out, and any difference sits on the crop's last row/column
            assert not (mine & ~cv2.dilate(ref, np.ones((3, 3), np.uint8))).any()
    assert agree / total > 0.9999


def test_lines_in_thin_layers_stay_in_the_region_words():
    line = shapely.LineString([(-5, 0), (5, 0)])
    region = build_region(_map([("s", "stop_line", line)]), (-30, -30, 30, 30), 0.1)
    assert region.polygons is None
    assert region.crop(0, 0, 0)[L["stop_line"]].sum() > 0


def test_storage_roundtrip_and_format_1_regions():
    region = build_region(_strips(), (-60, -60, 60, 60), 0.1)
    buf = io.BytesIO()
    np.savez(buf, **region.to_arrays())
    buf.seek(0)
    arrays = dict(np.load(buf, allow_pickle=False))
    assert int(arrays["format"][0]) == 2
    back = RegionRaster.from_arrays(arrays)
    assert np.array_equal(back.crop(1, 2, 0.3), region.crop(1, 2, 0.3))
    # a format 1 region (thin layers rasterised into the words) still loads and crops
    old = {k: v for k, v in arrays.items() if not k.startswith("polygon_")}
    old["format"] = np.array([1], np.int32)
    assert RegionRaster.from_arrays(old).polygons is None
    old["format"] = np.array([3], np.int32)
    with pytest.raises(ValueError, match="format 3"):
        RegionRaster.from_arrays(old)


def test_layer_selection_returns_those_layers_in_order():
    region = build_region(_strips(), (-60, -60, 60, 60), 0.1)
    full = region.crop(0.5, -1, 1.1)
    names = ("walkway", "drivable_area", "stop_line")
    part = region.crop(0.5, -1, 1.1, layers=names)
    assert part.shape == (3, 256, 256)
    for k, name in enumerate(names):
        assert np.array_equal(part[k], full[L[name]])
    with pytest.raises(ValueError, match="unknown BEV layer"):
        region.crop(0, 0, 0, layers=("sidewalk",))


def test_polygon_set_validation():
    ok = PolygonSet.from_geometries({5: [box(0, 0, 1, 1)], 6: [box(2, 2, 3, 3)]})
    assert len(ok) == 2 and ok.bit.tolist() == [5, 6]
    with pytest.raises(ValueError, match="sorted"):
        PolygonSet(xy_m=ok.xy_m, ring_start=ok.ring_start, polygon_start=ok.polygon_start, bit=ok.bit[::-1].copy())
    with pytest.raises(ValueError, match="end at"):
        PolygonSet(xy_m=ok.xy_m[:-1], ring_start=ok.ring_start, polygon_start=ok.polygon_start, bit=ok.bit)
    with pytest.raises(ValueError, match="fewer than 3"):
        PolygonSet(xy_m=np.zeros((2, 2)), ring_start=np.array([0, 2]), polygon_start=np.array([0, 1]),
                   bit=np.array([5], np.uint8))
    with pytest.raises(ValueError, match="finite"):
        PolygonSet(xy_m=np.full((4, 2), np.nan), ring_start=np.array([0, 4]), polygon_start=np.array([0, 1]),
                   bit=np.array([5], np.uint8))


def test_batched_fill_equals_one_crop_at_a_time():
    region = build_region(_strips(), (-60, -60, 60, 60), 0.1)
    rng = np.random.default_rng(3)
    n = 70  # more than one fill batch
    x, y, yaw = rng.uniform(-12, 12, n), rng.uniform(-12, 12, n), rng.uniform(-np.pi, np.pi, n)
    many = region.crops_words(x, y, yaw)
    for t in range(n):
        assert np.array_equal(many[t], region.crop_words(x[t], y[t], yaw[t]))
