"""The batched and packed crop paths equal the per-pose path they replace, bit for bit.

``_old_*`` are frozen copies of the earlier algorithm: one ``raster_from_ego_affine`` and one
``cv2.warpAffine`` per pose, the ``np.right_shift``-into-uint8 unpack, and blobs written as
``encode_bev(unpack(words))``.
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest
import shapely
import torch
from shapely.geometry import LineString, Point, Polygon, box

from mdnex import constants as C
from mdnex.format.bev import (
    decode_bev,
    decode_planes,
    encode_bev,
    encode_words,
    encode_words_batch,
    pack_planes,
    unpack_layers,
)
from mdnex.geometry.se2 import to_local
from mdnex.io.torch_dataset import _unpack_planes_ops, _unpack_words_ops, unpack_planes, unpack_words_torch
from mdnex.raster.draw import draw_geometries
from mdnex.raster.polygon_set import CROP_CENTER_PX
from mdnex.raster.region import ROUTE_WIDTH_M, build_region, crops_at, draw_route_layer

N_LAYERS = len(C.BEV_LAYERS)


def _old_unpack(words, n_layers=None, bits=None):
    words = np.asarray(words, dtype=np.uint16)
    shifts = np.asarray(range(n_layers) if bits is None else bits, dtype=np.uint16)
    out = np.empty(words.shape[:-2] + (len(shifts),) + words.shape[-2:], dtype=np.uint8)
    np.right_shift(words[..., None, :, :], shifts.reshape(-1, 1, 1), out=out, casting="unsafe")
    np.bitwise_and(out, 1, out=out)
    return out


def _old_crop_words(region, x, y, yaw, states):
    m = region.raster_from_ego_affine(x, y, yaw)
    size = (C.BEV_SIZE_PX, C.BEV_SIZE_PX)
    out = cv2.warpAffine(region.words, m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if states and region.signal_ids is not None:
        lut = region._signal_lut(states)
        if lut is not None:
            ids = cv2.warpAffine(region.signal_ids, m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            out |= lut[ids]
    if region.polygons is not None:
        region.polygons.fill_crops(out[None], np.array([x]), np.array([y]), np.array([yaw]), region.resolution_mpp)
    return out


def _old_draw_route_layer(layer, route_xy, x_m, y_m, yaw_rad, resolution_mpp):
    near = np.hypot(route_xy[:, 0] - x_m, route_xy[:, 1] - y_m) < 40.0
    near = near | np.roll(near, 1) | np.roll(near, -1)
    if near.sum() < 2:
        return
    ex, ey = to_local(route_xy[near, 0], route_xy[near, 1], x_m, y_m, yaw_rad)
    px = np.stack([CROP_CENTER_PX - ey / resolution_mpp, CROP_CENTER_PX - ex / resolution_mpp], axis=1)
    width = max(1, int(round(ROUTE_WIDTH_M / resolution_mpp)))
    runs = np.split(px, np.flatnonzero(np.diff(np.flatnonzero(near)) > 1) + 1)
    draw_geometries(layer, [shapely.linestrings(r) for r in runs if len(r) >= 2], lambda q: q, width, 0)


def _map(rows):
    return pd.DataFrame(rows, columns=["element_id", "layer", "geometry"])


def _region(seed=0):
    """Every layer: polygons, lines, thin polygons (filled per crop), a stop sign, signals and a route."""
    rng = np.random.default_rng(seed)
    rows = [("d", "drivable_area", Polygon([(-40, -12), (40, -12), (40, 12), (-40, 12)], [[(-2, -2), (2, -2),
                                                                                            (2, 2), (-2, 2)]])),
            ("lp", "lane_polygon", box(-40, -4, 40, 4)), ("L1", "lane_centerline", LineString([(-40, 0), (40, 0)])),
            ("L2", "lane_centerline", LineString([(0, -30), (0, 30)])),
            ("ld", "lane_divider", LineString([(-40, 2), (40, 2)])),
            ("re", "road_edge", LineString([(-40, 8), (40, 8)])),
            ("ss", "stop_sign", Point(6, 5)), ("sl", "stop_line", LineString([(9, -3), (9, 3)]))]
    for k in range(4):
        strip = shapely.affinity.rotate(box(-80, -1.5, 80, 1.5), rng.uniform(0, np.pi), use_radians=True)
        rows.append((f"w{k}", "walkway", shapely.affinity.translate(strip, *rng.uniform(-10, 10, 2))))
    rows += [("c", "crosswalk", box(-3, 4, 3, 7)), ("s", "stop_line", box(9.5, -3, 10, 3))]
    stops = pd.DataFrame({"lane_id": ["L1", "L2"], "stop_x_m": [10.0, 0.0], "stop_y_m": [0.0, 12.0]})
    route = np.column_stack([np.linspace(-30, 30, 40), 3 * np.sin(np.linspace(0, 3, 40))])
    return build_region(_map(rows), (-45, -45, 45, 45), 0.1, route_xy=route, signal_stops=stops)


def _poses(n, seed=1):
    rng = np.random.default_rng(seed)
    x, y, yaw = rng.uniform(-20, 20, n), rng.uniform(-10, 10, n), rng.uniform(-np.pi, np.pi, n)
    x[0], y[0], yaw[0] = 500.0, 500.0, 0.3  # off the region: empty
    states = [{"L1": ("red", "green", "yellow", "unknown", "flashing_red")[t % 5], "L2": "green"} if t % 3 else {}
              for t in range(n)]
    return x, y, yaw, states


def test_batched_crops_equal_the_old_per_pose_path():
    region = _region()
    x, y, yaw, states = _poses(70)  # more than one polygon-fill batch
    old = np.stack([_old_crop_words(region, x[t], y[t], yaw[t], states[t]) for t in range(len(x))])
    assert old.any() and old[:, :, :].max() >= 1 << (N_LAYERS - 1)  # every layer is exercised
    assert np.array_equal(region.crops_words(x, y, yaw, states), old)
    buf = np.zeros_like(old)
    assert region.crops_words(x, y, yaw, states, out=buf) is buf and np.array_equal(buf, old)
    layers = region.crops(x, y, yaw, states)
    assert layers.dtype == np.uint8 and np.array_equal(layers, _old_unpack(old, N_LAYERS))
    for t in range(0, len(x), 7):
        assert np.array_equal(region.crop_words(x[t], y[t], yaw[t], states[t]), old[t])
        assert np.array_equal(region.crop(x[t], y[t], yaw[t], states[t]), layers[t])
    m = region.raster_from_ego_affines(x, y, yaw)
    assert all(np.array_equal(m[t], region.raster_from_ego_affine(x[t], y[t], yaw[t])) for t in range(len(x)))


def test_affines_equal_per_pose_on_many_yaws():
    region = _region()
    rng = np.random.default_rng(7)
    x, y, yaw = rng.uniform(-1e3, 1e3, 5000), rng.uniform(-1e3, 1e3, 5000), rng.uniform(-10, 10, 5000)
    m = region.raster_from_ego_affines(x, y, yaw)
    for t in range(len(x)):
        assert np.array_equal(m[t], region.raster_from_ego_affine(x[t], y[t], yaw[t])), t


def test_crops_at_equals_per_episode_calls():
    regions = [_region(0), _region(1), _region(0)]
    x, y, yaw, states = _poses(3, seed=5)
    states[2] = None
    out = np.full((3, N_LAYERS, 256, 256), 7, np.uint8)
    crops_at(regions, x, y, yaw, states, out=out)
    for k, r in enumerate(regions):
        assert np.array_equal(out[k], _old_unpack(_old_crop_words(r, x[k], y[k], yaw[k], states[k] or {}), N_LAYERS))
    assert np.array_equal(crops_at(regions, x, y, yaw, states), out)
    with pytest.raises(ValueError, match="one pose"):
        crops_at(regions, x[:2], y[:2], yaw[:2])


def test_unpack_and_pack_planes_equal_the_old_codec():
    rng = np.random.default_rng(2)
    words = rng.integers(0, 1 << 16, (5, 256, 256), dtype=np.uint16)  # all 16 bits set somewhere
    for n in (1, 3, 8, 9, N_LAYERS, 16):
        assert np.array_equal(unpack_layers(words, n), _old_unpack(words, n))
        assert np.array_equal(unpack_layers(words[0], n), _old_unpack(words[0], n))
        planes = pack_planes(words, n)
        assert planes.shape == (5, n, 256 * 256 // 8)
        for t in range(len(words)):
            blob = encode_bev(_old_unpack(words[t], n))
            assert encode_words(words[t], n) == blob and encode_words_batch(words, n)[t] == blob
            assert planes[t].tobytes() == blob[9:]
            assert np.array_equal(decode_bev(blob), _old_unpack(words[t], n))
    for bits in ([0, 1, 3], [12, 2, 9], [15], [3, 3]):
        assert np.array_equal(unpack_layers(words, bits=bits), _old_unpack(words, bits=bits))
    out = np.zeros((2, N_LAYERS + 2, 256, 256), np.uint8)
    unpack_layers(words[:2], N_LAYERS, out=out[:, 1:-1])
    assert np.array_equal(out[:, 1:-1], _old_unpack(words[:2], N_LAYERS)) and not out[:, [0, -1]].any()


def test_torch_unpack_equals_numpy():
    rng = np.random.default_rng(3)
    words = rng.integers(0, 1 << 16, (4, 256, 256), dtype=np.uint16)
    ref = _old_unpack(words, N_LAYERS)
    got = unpack_words_torch(torch.from_numpy(words.view(np.int16)), N_LAYERS)
    assert got.dtype == torch.uint8 and np.array_equal(got.numpy(), ref)
    assert np.array_equal(unpack_words_torch(torch.from_numpy(words.view(np.int16)), N_LAYERS, torch.float32).numpy(),
                          ref.astype(np.float32))
    blobs = encode_words_batch(words, N_LAYERS)
    planes = torch.stack([torch.from_numpy(decode_planes(b)[3].copy()) for b in blobs])
    assert np.array_equal(unpack_planes(planes, 256, 256).numpy(), ref)
    assert decode_planes(blobs[0])[:3] == (N_LAYERS, 256, 256)
    # the torch-op paths that run on a device (checked here on CPU tensors)
    assert np.array_equal(_unpack_words_ops(torch.from_numpy(words.view(np.int16)), N_LAYERS).numpy(), ref)
    assert np.array_equal(_unpack_planes_ops(planes).reshape(4, N_LAYERS, 256, 256).numpy(), ref)


def test_frame_dataset_packed_bev_unpacks_to_the_stored_crop(tiny_dataset):
    import mdnex
    from mdnex.io.torch_dataset import FrameDataset

    fd = FrameDataset(mdnex.open_dataset(tiny_dataset), inputs=("bev", "bev_packed"))
    batch = torch.utils.data.default_collate([fd[i] for i in range(3)])
    assert batch["bev_packed"].dtype == torch.uint8 and batch["bev_packed"].shape[-1] == 256 * 256 // 8
    assert torch.equal(unpack_planes(batch["bev_packed"], 256, 256), batch["bev"])
    assert torch.equal(_unpack_planes_ops(batch["bev_packed"]).reshape(batch["bev"].shape), batch["bev"])


@pytest.mark.parametrize("res", C.BEV_RESOLUTIONS_MPP)
def test_route_layer_equals_the_old_shapely_route(res):
    rng = np.random.default_rng(11)
    t = np.linspace(0, 4 * np.pi, 300)
    loops = np.column_stack([60 * np.cos(t / 2), 35 * np.sin(t)])  # leaves and re-enters the window
    routes = [loops, loops.astype(np.float32), loops[:2], loops[:1], loops[::-1][:40],
              np.vstack([loops[:5], loops[-5:]])]  # start and end both near: np.roll's wrap-around
    for route in routes:
        for _ in range(12):
            x, y, yaw = *rng.uniform(-60, 60, 2), rng.uniform(-np.pi, np.pi)
            a, b = np.zeros((256, 256), np.uint8), np.zeros((256, 256), np.uint8)
            draw_route_layer(a, route, x, y, yaw, res)
            _old_draw_route_layer(b, route, x, y, yaw, res)
            assert np.array_equal(a, b)
        a, b = np.zeros((256, 256), np.uint8), np.zeros((256, 256), np.uint8)
        draw_route_layer(a, route, *route[0], 0.3, res)
        _old_draw_route_layer(b, route, *route[0], 0.3, res)
        assert np.array_equal(a, b) and (len(route) < 2 or a.any())
