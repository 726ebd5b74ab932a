"""Differential test: BEV crops from the region raster vs nuscenes-devkit ``get_map_mask``.

The devkit runs in its own venv (numpy < 2) through a subprocess. Its mask has the ego
heading along +column; ``np.rot90(np.flipud(mask), 1)`` makes it heading-up like ours.
Line layers are compared with a per-frame shapely rasterisation instead (the devkit's
line masks break under shapely 2 when a clipped line becomes a MultiLineString).
"""

from __future__ import annotations

import subprocess

import cv2
import numpy as np
import shapely

from mdnex import constants as C
from mdnex.converters.nuscenes.maps import ExpansionMap
from mdnex.converters.nuscenes.minimal import LOCATION, write_dataroot
from mdnex.raster.region import build_region

PAIRS = {"drivable_area": "drivable_area", "lane": "lane_surface", "ped_crossing": "crosswalk",
         "walkway": "walkway", "stop_line": "stop_line"}
L = {name: k for k, name in enumerate(C.BEV_LAYERS)}

DEVKIT_SCRIPT = r"""
import sys, numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap
root, loc, poses_path, out = sys.argv[1:5]
layers = sys.argv[5].split(",")
poses = np.load(poses_path)
m = NuScenesMap(dataroot=root, map_name=loc)
masks = np.stack([m.get_map_mask((x, y, 25.6, 25.6), np.degrees(yaw), layers, canvas_size=(256, 256))
                  for x, y, yaw in poses])
np.save(out, masks)
"""


def _poses(n=50, seed=11):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(440, 560, n), rng.uniform(1185, 1215, n), rng.uniform(-np.pi, np.pi, n)])


def _compare_with_devkit(root, location, poses, devkit_python, tmp_path):
    np.save(tmp_path / "poses.npy", poses)
    r = subprocess.run([str(devkit_python), "-c", DEVKIT_SCRIPT, str(root), location, str(tmp_path / "poses.npy"),
                        str(tmp_path / "masks.npy"), ",".join(PAIRS)], capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-2000:]
    masks = np.load(tmp_path / "masks.npy")   # (P, layers, 256, 256), devkit orientation
    emap = ExpansionMap(root / "maps" / "expansion" / f"{location}.json")
    lo, hi = poses[:, :2].min(0) - 30, poses[:, :2].max(0) + 30
    region = build_region(emap.elements, (lo[0], lo[1], hi[0], hi[1]), 0.1)
    inter = {k: 0 for k in PAIRS}
    union = {k: 0 for k in PAIRS}
    far = {k: 0 for k in PAIRS}
    kernel = np.ones((3, 3), np.uint8)
    for p, (x, y, yaw) in enumerate(poses):
        crop = region.crop(x, y, yaw)
        for li, (dk, ours) in enumerate(PAIRS.items()):
            theirs = np.ascontiguousarray(np.rot90(np.flipud(masks[p, li]), 1)).astype(np.uint8)
            mine = crop[L[ours]]
            inter[dk] += int((theirs & mine).sum())
            union[dk] += int((theirs | mine).sum())
            # disagreement more than one pixel away from the other mask
            far[dk] += int((mine & ~cv2.dilate(theirs, kernel).astype(bool)).sum())
            far[dk] += int((theirs & ~cv2.dilate(mine, kernel).astype(bool)).sum())
    return {dk: (inter[dk] / max(union[dk], 1), union[dk], far[dk]) for dk in PAIRS}


MIN_IOU = {"drivable_area": 0.98, "lane": 0.98, "ped_crossing": 0.98, "walkway": 0.98, "stop_line": 0.98}
"""Wide layers come from the region words (two quantisations, IoU about 0.99); crosswalks,
walkways and stop lines are filled per crop the way the devkit fills them (clip, round the
vertices, fill), which gives IoU above 0.99 on both maps."""


def _check(result, min_union=2000):
    for dk, (iou, union, far) in result.items():
        assert union > min_union, f"{dk} barely appears in the test poses"
        assert iou >= MIN_IOU[dk], f"{dk}: IoU {iou:.4f}"
        # at most 0.5 % of the pixels disagree by more than one pixel (thin polygons' corners)
        assert far <= 5e-3 * union, f"{dk}: {far} pixels off by more than 1 px"


def test_polygon_layers_match_devkit_get_map_mask(tmp_path, devkit_python):
    root = write_dataroot(tmp_path / "nus")
    _check(_compare_with_devkit(root, LOCATION, _poses(), devkit_python, tmp_path))


def test_synth_map_matches_devkit_get_map_mask(tmp_path, devkit_python):
    """The same comparison on a ``mdnex synth`` town (50 poses near its lanes)."""
    import mdnex.synth.nuscenes_map as nmap
    import mdnex.synth.scene as scene
    root = tmp_path / "syn"
    (root / "maps" / "expansion").mkdir(parents=True)
    path = root / "maps" / "expansion" / f"{LOCATION}.json"
    path.write_bytes(nmap.map_expansion_bytes(scene.town_for(LOCATION, 0)))
    el = ExpansionMap(path).elements
    lanes = el[el["layer"] == "lane_centerline"]["geometry"].to_numpy()
    rng = np.random.default_rng(2)
    pick = lanes[rng.integers(0, len(lanes), 50)]
    pts = shapely.line_interpolate_point(pick, rng.uniform(0, 1, 50), normalized=True)
    xy = shapely.get_coordinates(pts) + rng.normal(0, 2.0, (50, 2))
    poses = np.column_stack([xy, rng.uniform(-np.pi, np.pi, 50)])
    _check(_compare_with_devkit(root, LOCATION, poses, devkit_python, tmp_path), min_union=500)


def _reference_lines(lines, x, y, yaw, res=0.1):
    """Per-frame rasterisation: clip to the crop, move into crop pixels, draw 2 px lines."""
    c, s = np.cos(yaw), np.sin(yaw)
    patch = shapely.Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in
                             ((-20, -20), (20, -20), (20, 20), (-20, 20))])
    out = np.zeros((256, 256), np.uint8)
    for g in lines:
        g = g.intersection(patch)
        for part in shapely.get_parts(g):
            if part.is_empty or part.geom_type != "LineString":
                continue
            xy = np.asarray(part.coords)[:, :2]
            dx, dy = xy[:, 0] - x, xy[:, 1] - y
            xe, ye = c * dx + s * dy, -s * dx + c * dy
            px = np.column_stack([127 - ye / res, 127 - xe / res])
            cv2.polylines(out, [np.round(px * 16).astype(np.int32)], False, 1, 2, cv2.LINE_8, 4)
    return out


def test_line_layers_match_per_frame_shapely_rasterisation(tmp_path):
    root = write_dataroot(tmp_path / "nus")
    emap = ExpansionMap(root / "maps" / "expansion" / f"{LOCATION}.json")
    el = emap.elements
    region = build_region(el, (400, 1150, 600, 1250), 0.1)
    groups = {"lane_divider": el[el["layer"] == "lane_divider"]["geometry"].tolist(),
              "road_edge": el[el["layer"].isin(["road_edge", "road_divider"])]["geometry"].tolist()}
    kernel = np.ones((3, 3), np.uint8)
    seen = {k: 0 for k in groups}
    for x, y, yaw in _poses(50, seed=5):
        crop = region.crop(x, y, yaw)
        for name, lines in groups.items():
            ref = _reference_lines(lines, x, y, yaw)
            got = crop[L[name]]
            if not ref.any() and not got.any():
                continue
            seen[name] += 1
            # lines on two rotated grids: compare with a 1-pixel tolerance both ways
            assert (got & cv2.dilate(ref, kernel)).sum() >= 0.99 * got.sum()
            assert (ref & cv2.dilate(got, kernel)).sum() >= 0.99 * ref.sum()
    assert min(seen.values()) >= 10
