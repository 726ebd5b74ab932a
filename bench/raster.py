"""BEV crops per second per core: cached region raster vs per-frame rasterisation vs nuscenes-devkit.

Same map, same 200 poses along an ego track, same layers, one run. Map: a nuScenes map
expansion (``--map PATH``, e.g. a ``mdnex synth`` location); or ``--scenarionet PKL``, the
real lane polygons and dividers of a ScenarioNet nuScenes scene (e.g. scene-0061 of the real
data folder) written as a map expansion, with poses along its real ego track; else the
minimal junction map.
Methods:
  * cached: one region raster (built once, timed separately), then per pose one
    ``cv2.warpAffine(INTER_NEAREST | WARP_INVERSE_MAP)`` on the packed words (+ bit unpack);
  * per-frame: shapely STRtree query + affine transform + ``cv2.fillPoly`` / ``polylines``;
  * devkit: ``NuScenesMap.get_map_mask`` in the devkit venv (subprocess, timed inside it).
Anchors (perf-anchors.md, 3 layers): devkit 76 ms, per-frame 0.90 ms, cached 0.25 ms per crop.
Target: >= 5,000 cached multi-layer crops/s per core.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import shapely

from mdnex import constants as C
from mdnex.converters.nuscenes.maps import ExpansionMap
from mdnex.converters.nuscenes.minimal import LOCATION, write_dataroot
from mdnex.converters.scenarionet.unpickle import load as scenarionet_load
from mdnex.raster.draw import draw_geometries
from mdnex.raster.region import MAP_TO_BEV, build_region
from mdnex.synth.nuscenes_map import MapExpansionBuilder

REPO = Path(__file__).resolve().parents[1]
N_POSES = 200
REPEATS = 5
THREE = {"drivable_area": "drivable_area", "lane": "lane_surface", "lane_divider": "lane_divider"}


def _track(elements, n):
    """Poses along the longest lane centreline (the ego drives it), yaw = its tangent."""
    lanes = elements[elements["layer"] == "lane_centerline"]["geometry"].to_numpy()
    line = lanes[int(np.argmax(shapely.length(lanes)))]
    s = np.linspace(0.05, 0.95, n) * line.length
    p = shapely.get_coordinates(shapely.line_interpolate_point(line, s))
    q = shapely.get_coordinates(shapely.line_interpolate_point(line, np.minimum(s + 0.5, line.length)))
    yaw = np.arctan2(q[:, 1] - p[:, 1], q[:, 0] - p[:, 0])
    return np.column_stack([p, yaw])


def _per_frame(tree, geoms, layer_of, poses, wanted, res=0.1):
    """Reference per-frame rasteriser: query, move into crop pixels, draw; (256, 256) per layer."""
    out = np.zeros((len(wanted), 256, 256), np.uint8)
    line_px = 2
    for x, y, yaw in poses:
        c, s = np.cos(yaw), np.sin(yaw)
        idx = tree.query(shapely.box(x - 18.2, y - 18.2, x + 18.2, y + 18.2))

        def to_px(xy):
            dx, dy = xy[:, 0] - x, xy[:, 1] - y
            return np.column_stack([127 - (-s * dx + c * dy) / res, 127 - (c * dx + s * dy) / res])

        out[:] = 0
        for k, name in enumerate(wanted):
            sel = idx[layer_of[idx] == name]
            if len(sel):
                draw_geometries(out[k], geoms[sel], to_px, line_px, 10)
    return out


def _devkit(root: Path, location: str, poses: np.ndarray, layers: list[str]) -> dict | None:
    exe = REPO / ".venv-devkit" / "bin" / "python"
    if not exe.exists():
        return None
    script = r"""
import sys, time, json, numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap
root, loc, poses_path = sys.argv[1:4]
layers = sys.argv[4].split(",")
poses = np.load(poses_path)
m = NuScenesMap(dataroot=root, map_name=loc)
out = {}
for name, ls in (("3 layers", layers), ("polygon layers only", [l for l in layers if l != "lane_divider"])):
    times, fails = [], 0
    for x, y, yaw in poses:
        t = time.perf_counter()
        try:
            m.get_map_mask((x, y, 25.6, 25.6), np.degrees(yaw), ls, canvas_size=(256, 256))
        except TypeError:
            fails += 1
            continue
        times.append(time.perf_counter() - t)
    out[name] = {"median_ms": float(np.median(times)) * 1e3 if times else None, "failed_calls": fails}
print(json.dumps(out))
"""
    with tempfile.TemporaryDirectory() as d:
        np.save(Path(d) / "p.npy", poses)
        r = subprocess.run([str(exe), "-c", script, str(root), location, str(Path(d) / "p.npy"), ",".join(layers)],
                           capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def _scenarionet_dataroot(pkl: Path, root: Path) -> tuple[Path, np.ndarray]:
    """A map expansion of a real ScenarioNet (nuScenes) scene's lane polygons and dividers.

    Drivable area = the union of the lane polygons (the scene file has no drivable-area
    records). Returns the expansion path and N_POSES (x, y, yaw) poses along the ego track.
    """
    sd = scenarionet_load(pkl)
    b = MapExpansionBuilder(LOCATION, 0)
    lanes = []
    for fid, f in sd["map_features"].items():
        kind = str(f.get("type", ""))
        if kind.startswith("LANE") and len(f.get("polygon", [])) >= 3:
            poly = shapely.make_valid(shapely.Polygon(np.asarray(f["polygon"], float)[:, :2]))
            for k, part in enumerate(g for g in shapely.get_parts(poly) if g.geom_type == "Polygon"):
                lanes.append(part)
                b.layers["lane"].append({"token": b.tok("lane", fid, k), "lane_type": "CAR",
                                         "polygon_token": b.polygon(np.asarray(part.exterior.coords), ("l", fid, k)),
                                         "from_edge_line_token": "", "to_edge_line_token": "",
                                         "left_lane_divider_segments": [], "right_lane_divider_segments": []})
        elif kind.startswith("ROAD_LINE") and len(f.get("polyline", [])) >= 2:
            b.layers["lane_divider"].append({"token": b.tok("divider", fid), "road_segment_token": "",
                                             "line_token": b.line(np.asarray(f["polyline"], float), ("d", fid)),
                                             "lane_divider_segments": []})
    union = shapely.union_all(lanes)
    b.layers["drivable_area"].append({"token": b.tok("drivable_area"), "polygon_tokens": [
        b.polygon(np.asarray(p.exterior.coords), ("da", i), [np.asarray(r.coords) for r in p.interiors])
        for i, p in enumerate(g for g in shapely.get_parts(union) if g.geom_type == "Polygon")]})
    lo, hi = np.asarray(union.bounds[:2]), np.asarray(union.bounds[2:])
    js = {"version": "1.3", "canvas_edge": [float(hi[0] - min(lo[0], 0)), float(hi[1] - min(lo[1], 0))],
          **b.layers, "arcline_path_3": {}, "connectivity": {}}
    path = root / "maps" / "expansion" / f"{LOCATION}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(js))
    ego = sd["tracks"][sd["metadata"]["sdc_id"]]["state"]
    ok = np.asarray(ego["valid"], bool)
    xy, heading = np.asarray(ego["position"], float)[ok, :2], np.asarray(ego["heading"], float)[ok]
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    q = np.linspace(0, s[-1], N_POSES)
    yaw = np.interp(q, s, np.unwrap(heading))
    return path, np.column_stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1]), yaw])


def _median_ms(fn, n, repeats=REPEATS) -> float:
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t) / n * 1e3)
    return float(np.median(runs))


def main(argv=()) -> dict:
    cv2.setNumThreads(1)
    argv = list(argv)
    tmp = tempfile.TemporaryDirectory()
    poses = None
    if "--map" in argv:
        map_path = Path(argv[argv.index("--map") + 1])
        root = map_path.parents[2]
    elif "--scenarionet" in argv:
        root = Path(tmp.name) / "real"
        map_path, poses = _scenarionet_dataroot(Path(argv[argv.index("--scenarionet") + 1]), root)
    else:
        root = write_dataroot(Path(tmp.name) / "nus")
        map_path = root / "maps" / "expansion" / f"{LOCATION}.json"
    em = ExpansionMap(map_path)
    el = em.elements
    if poses is None:
        poses = _track(el, N_POSES)
    lo, hi = poses[:, :2].min(0) - C.REGION_MARGIN_M, poses[:, :2].max(0) + C.REGION_MARGIN_M
    bounds = (lo[0], lo[1], hi[0], hi[1])

    t = time.perf_counter()
    # as a converter does: the region holds the elements that reach into it
    local = el[shapely.intersects(el["geometry"].to_numpy(), shapely.box(*bounds))]
    region = build_region(local, bounds, 0.1, route_xy=poses[:, :2])
    build_s = time.perf_counter() - t
    x, y, yaw = poses.T
    res = {}
    def one_by_one(r=region):  # how a loader asks: one crop at a time, all 13 layers unpacked
        for t in range(N_POSES):
            r.crop(x[t], y[t], yaw[t])

    res["cached_all_layers_ms"] = _median_ms(one_by_one, N_POSES)
    # the same without the per-crop fill of the thin polygon layers (they are then missing)
    words_only = dataclasses.replace(region, polygons=None)
    res["cached_all_layers_words_only_ms"] = _median_ms(lambda: one_by_one(words_only), N_POSES)
    res["cached_all_layers_batch_ms"] = _median_ms(lambda: region.crops(x, y, yaw), N_POSES)
    res["cached_packed_words_ms"] = _median_ms(lambda: region.crops_words(x, y, yaw), N_POSES)
    # the 3-layer variant of the anchor: the same warp, unpack of 3 bits only
    three_layers = tuple(THREE.values())

    def three():
        for t in range(N_POSES):
            region.crop(x[t], y[t], yaw[t], layers=three_layers)

    res["cached_3_layers_ms"] = _median_ms(three, N_POSES)

    layer_bev = np.array([MAP_TO_BEV.get(l, "") for l in el["layer"]], dtype=object)
    geoms = el["geometry"].to_numpy()
    tree = shapely.STRtree(geoms)
    res["per_frame_3_layers_ms"] = _median_ms(lambda: _per_frame(tree, geoms, layer_bev, poses, list(three_layers)),
                                              N_POSES, 3)
    all_static = [l for l in C.BEV_LAYERS if l in set(MAP_TO_BEV.values())]
    res["per_frame_all_static_layers_ms"] = _median_ms(
        lambda: _per_frame(tree, geoms, layer_bev, poses, all_static), N_POSES, 3)
    dk = _devkit(root, map_path.stem, poses, list(THREE))
    tmp.cleanup()

    out = {
        "map": str(map_path.name), "map_elements": int(len(el)), "poses": N_POSES,
        "region": {"shape_px": list(region.words.shape), "build_s": round(build_s, 4),
                   "mbytes": round(region.words.nbytes / 1e6, 2)},
        "ms_per_crop": {k: round(v, 4) for k, v in res.items()},
        "crops_per_s_per_core": {
            "cached_all_13_layers": round(1e3 / res["cached_all_layers_ms"]),
            "cached_packed_words": round(1e3 / res["cached_packed_words_ms"]),
            "cached_3_layers": round(1e3 / res["cached_3_layers_ms"]),
            "per_frame_3_layers": round(1e3 / res["per_frame_3_layers_ms"]),
        },
        "ratios": {"per_frame_3 / cached_3": round(res["per_frame_3_layers_ms"] / res["cached_3_layers_ms"], 2),
                   "per_frame_all / cached_all": round(res["per_frame_all_static_layers_ms"]
                                                       / res["cached_all_layers_ms"], 2)},
        "devkit_get_map_mask": dk,
        "anchors_ms": {"devkit": 76, "per_frame": 0.90, "cached": 0.25},
    }
    if dk and isinstance(dk.get("3 layers"), dict) and dk["3 layers"].get("median_ms"):
        out["ratios"]["devkit_3 / cached_3"] = round(dk["3 layers"]["median_ms"] / res["cached_3_layers_ms"], 1)
    if dk and isinstance(dk.get("polygon layers only"), dict) and dk["polygon layers only"].get("median_ms"):
        out["ratios"]["devkit_polygons / cached_3"] = round(dk["polygon layers only"]["median_ms"]
                                                            / res["cached_3_layers_ms"], 1)
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:]), indent=2))
