"""Region raster and crop conventions (pixel centres, orientation, layers, storage)."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pandas as pd
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon, box

from mdnex import constants as C
from mdnex.format.bev import decode_bev, encode_words
from mdnex.raster.draw import lane_chevrons
from mdnex.raster.region import RegionRaster, build_region, unpack_words

L = {name: k for k, name in enumerate(C.BEV_LAYERS)}


def _map(rows):
    return pd.DataFrame(rows, columns=["element_id", "layer", "geometry"])


def _ego_to_world(xe, ye, x, y, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return x + c * xe - s * ye, y + s * xe + c * ye


@pytest.mark.parametrize("res", C.BEV_RESOLUTIONS_MPP)
@pytest.mark.parametrize("yaw", [0.0, 0.9, -2.4, np.pi])
def test_pixel_centre_convention(res, yaw):
    # a tiny square around the ego-frame point (6 px ahead, 20 px to the left) lights exactly that pixel
    ex, ey, yaw0 = 3.2, -4.0, yaw  # on a region pixel centre at every resolution
    xe, ye = 6 * res, 20 * res
    cx, cy = _ego_to_world(xe, ye, ex, ey, yaw0)
    sq = shapely.affinity.rotate(box(cx - 0.3 * res, cy - 0.3 * res, cx + 0.3 * res, cy + 0.3 * res), yaw0,
                                 origin=(cx, cy), use_radians=True)
    r = build_region(_map([("p", "crosswalk", sq)]), (-40, -40, 40, 40), res)
    crop = r.crop(ex, ey, yaw0)
    on = np.argwhere(crop[L["crosswalk"]])
    # cv2.fillPoly also sets pixels its edges touch, so a sub-pixel square may light a neighbour
    assert [127 - 6, 127 - 20] in on.tolist()
    assert np.abs(on - [127 - 6, 127 - 20]).max() <= 1 and len(on) <= 4
    if yaw == 0.0:
        assert on.tolist() == [[127 - 6, 127 - 20]]
    assert crop.shape == (len(C.BEV_LAYERS), 256, 256) and crop.dtype == np.uint8


def test_heading_up_orientation():
    # drivable square ahead-left of an east-facing ego: top-left of the crop; facing north it is ahead-right
    sq = box(5, 5, 10, 10)
    r = build_region(_map([("d", "drivable_area", sq)]), (-60, -60, 60, 60), 0.1)
    rows, cols = np.nonzero(r.crop(0, 0, 0.0)[L["drivable_area"]])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (27, 77, 27, 77)
    rows, cols = np.nonzero(r.crop(0, 0, np.pi / 2)[L["drivable_area"]])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (27, 77, 177, 227)


def _first_principles(geoms, x, y, yaw, res, line_px):
    """Per-frame reference: move geometry into crop pixel coordinates and draw it directly."""
    c, s = np.cos(yaw), np.sin(yaw)

    def to_px(xy):
        dx, dy = xy[:, 0] - x, xy[:, 1] - y
        xe, ye = c * dx + s * dy, -s * dx + c * dy
        return np.column_stack([127 - ye / res, 127 - xe / res])

    out = np.zeros((256, 256), np.uint8)
    for g in geoms:
        for part in shapely.get_parts(g):
            if part.geom_type == "Polygon":
                rings = [np.round(to_px(np.asarray(part.exterior.coords)) * 16).astype(np.int32)]
                rings += [np.round(to_px(np.asarray(h.coords)) * 16).astype(np.int32) for h in part.interiors]
                cv2.fillPoly(out, rings, 1, cv2.LINE_8, 4)
            else:
                pts = np.round(to_px(np.asarray(part.coords)) * 16).astype(np.int32)
                cv2.polylines(out, [pts], False, 1, line_px, cv2.LINE_8, 4)
    return out


def test_crops_match_per_frame_rasterisation():
    rng = np.random.default_rng(3)
    polys = [Point(rng.uniform(-30, 30), rng.uniform(-30, 30)).buffer(rng.uniform(1, 6), 5) for _ in range(25)]
    holed = Polygon(box(-8, -8, 8, 8).exterior.coords, [box(-3, -3, 3, 3).exterior.coords])
    lines = [LineString(rng.uniform(-35, 35, size=(4, 2))) for _ in range(15)]
    mt = _map([(f"p{i}", "walkway", g) for i, g in enumerate(polys + [holed])]
              + [(f"l{i}", "lane_divider", g) for i, g in enumerate(lines)])
    r = build_region(mt, (-45, -45, 45, 45), 0.1)
    for _ in range(20):
        x, y, yaw = rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-np.pi, np.pi)
        crop = r.crop(x, y, yaw)
        ref = _first_principles(polys + [holed], x, y, yaw, 0.1, 2)
        inter, union = (crop[L["walkway"]] & ref).sum(), (crop[L["walkway"]] | ref).sum()
        assert union == 0 or inter / union >= 0.98
        ref_l = _first_principles(lines, x, y, yaw, 0.1, 2)
        got = crop[L["lane_divider"]]
        if ref_l.sum():
            near = cv2.dilate(ref_l, np.ones((3, 3), np.uint8))
            assert (got & near).sum() / max(got.sum(), 1) >= 0.99
            near_got = cv2.dilate(got, np.ones((3, 3), np.uint8))
            assert (ref_l & near_got).sum() / ref_l.sum() >= 0.99


def test_holes_stay_empty_and_overlaps_stay_filled():
    holed = Polygon(box(-8, -8, 8, 8).exterior.coords, [box(-3, -3, 3, 3).exterior.coords])
    a, b = box(9, 4, 11, 8), box(10, 4, 12, 8)  # overlapping: even-odd filling would punch a hole
    r = build_region(_map([("h", "drivable_area", holed), ("a", "drivable_area", a), ("b", "drivable_area", b)]),
                     (-30, -30, 30, 30), 0.1)
    da = r.crop(0, 0, 0)[L["drivable_area"]]
    assert da[127, 127] == 0 and da[127 - 60, 127] == 1  # hole centre empty, ring filled
    assert da[127 - 105, 127 - 60] == 1  # inside both a and b (x = 10.5 m, y = 6 m)


def test_layers_route_stop_sign_and_mapping():
    mt = _map([("e", "road_edge", LineString([(-20, 5), (20, 5)])),
               ("rd", "road_divider", LineString([(-20, -5), (20, -5)])),
               ("s", "stop_sign", Point(4, 2)),
               ("sl", "stop_line", box(6, -2, 6.5, 2)),
               ("tl", "traffic_light", Point(1, 1))])
    r = build_region(mt, (-30, -30, 30, 30), 0.1, route_xy=np.array([[0, 0], [30, 0]]))
    crop = r.crop(0, 0, 0)
    assert crop[L["road_edge"], :, 127 - 50].sum() > 0 and crop[L["road_edge"], :, 127 + 50].sum() > 0
    assert crop[L["stop_sign"], 127 - 40, 127 - 20] == 1
    assert crop[L["stop_line"], 127 - 62, 127] == 1
    assert crop[L["route"], :128, 127].all() and crop[L["route"], 200, 127] == 0
    for name in ("lane_surface", "crosswalk", "signal_red", "signal_green"):
        assert crop[L[name]].sum() == 0


def test_lanes_fill_drivable_area_when_the_source_has_none():
    r = build_region(_map([("lp", "lane_polygon", box(-10, -2, 10, 2))]), (-30, -30, 30, 30), 0.1)
    c = r.crop(0, 0, 0)
    assert c[L["lane_surface"], 127, 127] == 1 and c[L["drivable_area"], 127, 127] == 1


def test_lane_direction_chevrons_point_along_travel():
    fwd = LineString([(-20, 0), (20, 0)])
    (v,) = lane_chevrons([LineString([(0, 0), (3, 0)])])
    left, tip, right = np.asarray(v.coords)
    assert tip[0] > left[0] and tip[0] > right[0] and left[1] > 0 > right[1]
    a = build_region(_map([("l", "lane_centerline", fwd)]), (-30, -30, 30, 30), 0.1).crop(0, 0, 0)
    b = build_region(_map([("l", "lane_centerline", fwd.reverse())]), (-30, -30, 30, 30), 0.1).crop(0, 0, 0)
    ca, cb = a[L["lane_centerline"]], b[L["lane_centerline"]]
    assert not np.array_equal(ca, cb)

    def arm_row(img):  # mean row of the chevron arms near the apex at x = 2 m (row 107)
        win = img[95:121].copy()
        win[:, 125:130] = 0  # drop the centreline itself
        return 95 + np.argwhere(win)[:, 0].mean()

    # travel +x: arms trail behind the apex (larger rows); reversed lane: arms ahead of it
    assert arm_row(ca) > 109 and arm_row(cb) < 105


def test_signal_states_fill_the_stop_bars():
    lane = LineString([(-20, 0), (40, 0)])
    stops = pd.DataFrame({"lane_id": ["L1", "L2"], "stop_x_m": [10.0, 10.0], "stop_y_m": [0.0, 30.0]})
    r = build_region(_map([("L1", "lane_centerline", lane)]), (-30, -30, 50, 50), 0.1, signal_stops=stops)
    assert r.signal_lane_ids == ("L1", "L2")
    px = (127 - 97, 127)  # 0.3 m behind the stop point at x = 10 m
    red = r.crop(0, 0, 0, {"L1": "red"})
    assert red[L["signal_red"]][px] == 1 and red[L["signal_green"]].sum() == 0
    assert r.crop(0, 0, 0, {"L1": "flashing_yellow"})[L["signal_yellow"]][px] == 1
    assert r.crop(0, 0, 0, {"L1": "unknown"})[[L["signal_red"], L["signal_yellow"], L["signal_green"]]].sum() == 0
    assert r.crop(0, 0, 0)[L["signal_red"]].sum() == 0
    # bar across the lane: 3.5 m wide, 0.6 m deep
    bar = red[L["signal_red"]]
    rows, cols = np.nonzero(bar)
    assert 34 <= cols.max() - cols.min() + 1 <= 36 and 5 <= rows.max() - rows.min() + 1 <= 7
    per = r.crops([0, 0], [0, 0], [0, 0], [{"L1": "green"}, {"L1": "red"}])
    assert per[0, L["signal_green"]][px] == 1 and per[1, L["signal_red"]][px] == 1


def test_crops_words_codec_and_storage_roundtrip(tmp_path):
    mt = _map([("d", "drivable_area", box(-10, -10, 25, 10)), ("l", "lane_divider", LineString([(-5, 1), (20, 1)]))])
    stops = pd.DataFrame({"lane_id": ["x"], "stop_x_m": [5.0], "stop_y_m": [0.0]})
    r = build_region(mt, (-30, -30, 30, 30), 0.4, route_xy=np.array([[0, 0], [10, 3]]), signal_stops=stops)
    xs, ys, yaws = np.array([0.0, 2.5, -3]), np.array([0.0, 1.0, 2]), np.array([0.0, 0.5, -1.0])
    many = r.crops(xs, ys, yaws)
    words = r.crops_words(xs, ys, yaws)
    for t in range(3):
        assert np.array_equal(many[t], r.crop(xs[t], ys[t], yaws[t]))
        assert np.array_equal(decode_bev(encode_words(words[t], len(C.BEV_LAYERS))), many[t])
    buf = io.BytesIO()
    np.savez(buf, **r.to_arrays())
    buf.seek(0)
    back = RegionRaster.from_arrays(dict(np.load(buf, allow_pickle=False)))
    assert back.resolution_mpp == 0.4 and back.signal_lane_ids == ("x",)
    assert np.array_equal(back.crops(xs, ys, yaws, [{"x": "red"}] * 3), r.crops(xs, ys, yaws, [{"x": "red"}] * 3))
    bad = r.to_arrays()
    del bad["words"]
    with pytest.raises(ValueError, match="words"):
        RegionRaster.from_arrays(bad)


def test_crop_outside_region_is_empty_and_affine_is_exact():
    r = build_region(_map([("d", "drivable_area", box(-30, -30, 30, 30))]), (-30, -30, 30, 30), 0.1)
    assert r.crop(500, 500, 0.3).sum() == 0
    m = r.raster_from_ego_affine(1.0, 2.0, 0.4)
    # crop pixel (i, j) -> region pixel -> metres equals the ego-frame point ((127-i) res, (127-j) res)
    i, j = 40, 200
    c, rr = m @ np.array([j, i, 1.0])
    wx, wy = r.x0_m + c * 0.1, r.y0_m + rr * 0.1
    ex, ey = _ego_to_world((127 - i) * 0.1, (127 - j) * 0.1, 1.0, 2.0, 0.4)
    assert np.allclose([wx, wy], [ex, ey])


def test_unpack_and_validation():
    w = np.array([[0b1000000000101]], dtype=np.uint16)
    u = unpack_words(w, 13)
    assert u[:, 0, 0].tolist() == [1, 0, 1] + [0] * 9 + [1]
    with pytest.raises(ValueError):
        build_region(None, (0, 0, -1, 5))
    with pytest.raises(ValueError):
        RegionRaster(words=np.zeros((4, 4), np.uint8), x0_m=0, y0_m=0, resolution_mpp=0.1)
