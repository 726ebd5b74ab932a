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

``bev_crops`` (all 13 layers, crops/s per core, every method run once per round, rounds
interleaved so the ratios share the load): the earlier algorithm (``_old_*``, frozen copies:
one affine + one warp per pose, unpack by ``np.right_shift`` into uint8, blobs as
``encode_bev(unpack(words))``) against the current paths, for the stored crops (packed words,
blobs, uint8 layers, torch unpack of the words) and for the simulator's per-step crops
(``SIM_EPISODES`` episodes, one pose each per step, ``crops_at``). Every new output is checked
equal to the old one before timing.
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
from mdnex.format.bev import encode_bev, encode_words_batch, unpack_layers
from mdnex.geometry.se2 import to_local
from mdnex.raster.draw import draw_geometries
from mdnex.raster.polygon_set import CROP_CENTER_PX
from mdnex.raster.region import MAP_TO_BEV, ROUTE_WIDTH_M, build_region, crops_at, draw_route_layer
from mdnex.synth.nuscenes_map import MapExpansionBuilder

REPO = Path(__file__).resolve().parents[1]
N_POSES = 200
REPEATS = 5
THREE = {"drivable_area": "drivable_area", "lane": "lane_surface", "lane_divider": "lane_divider"}
SIM_EPISODES = 8
"""Episodes per simulator step in the per-step crop figure."""
TORCH_BATCH = 32
"""Crops per torch unpack call (a training batch)."""


# --- the earlier crop algorithm, kept verbatim as the anchor -------------------------------------
def _old_unpack(words, n_layers, out=None):
    words = np.asarray(words, dtype=np.uint16)
    shifts = np.asarray(range(n_layers), dtype=np.uint16)
    if out is None:
        out = np.empty(words.shape[:-2] + (len(shifts),) + words.shape[-2:], dtype=np.uint8)
    np.right_shift(words[..., None, :, :], shifts.reshape(-1, 1, 1), out=out, casting="unsafe")
    np.bitwise_and(out, 1, out=out)
    return out


def _old_warp_words(region, x_m, y_m, yaw_rad, signal_states):
    m = region.raster_from_ego_affine(x_m, y_m, yaw_rad)
    size = (C.BEV_SIZE_PX, C.BEV_SIZE_PX)
    out = cv2.warpAffine(region.words, m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if signal_states and region.signal_ids is not None:
        lut = region._signal_lut(signal_states)
        if lut is not None:
            ids = cv2.warpAffine(region.signal_ids, m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            out |= lut[ids]
    return out


def _old_crops_words(region, x_m, y_m, yaw_rad, signal_states_per_frame=None):
    x, y, yaw = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (x_m, y_m, yaw_rad))
    n = len(x)
    out = np.empty((n, C.BEV_SIZE_PX, C.BEV_SIZE_PX), dtype=np.uint16)
    for t in range(n):
        out[t] = _old_warp_words(region, x[t], y[t], yaw[t],
                                 signal_states_per_frame[t] if signal_states_per_frame is not None else None)
    if region.polygons is not None:
        for a in range(0, n, 64):
            z = slice(a, a + 64)
            region.polygons.fill_crops(out[z], x[z], y[z], yaw[z], region.resolution_mpp)
    return out


def _old_crops(region, x_m, y_m, yaw_rad, signal_states_per_frame=None):
    words = _old_crops_words(region, x_m, y_m, yaw_rad, signal_states_per_frame)
    n_layers = len(region.layers)
    out = np.empty((len(words), n_layers, C.BEV_SIZE_PX, C.BEV_SIZE_PX), dtype=np.uint8)
    for t in range(len(words)):
        _old_unpack(words[t], n_layers, out=out[t])
    return out


def _old_sim_step(regions, x, y, yaw, states, route_xy=None):
    """The simulator's per-step crop as it was: one ``crops`` call per episode, copied into the batch,
    then (``route_xy`` given) the navigation route redrawn into the route layer."""
    out = np.zeros((len(regions), len(C.BEV_LAYERS), C.BEV_SIZE_PX, C.BEV_SIZE_PX), np.uint8)
    for k, region in enumerate(regions):
        crop = _old_crops(region, x[k], y[k], yaw[k], [states[k] or {}])[0]
        out[k, : crop.shape[0]] = crop
        if route_xy is not None:
            layer = out[k, region.layers.index("route")]
            layer[:] = 0
            _old_draw_route_layer(layer, route_xy, x[k], y[k], yaw[k], region.resolution_mpp)
    return out


def _new_sim_step(regions, x, y, yaw, states, route_xy=None):
    """The simulator's per-step crop now (``metrics/rollout.py``): one ``crops_at`` call, then the route."""
    out = np.zeros((len(regions), len(C.BEV_LAYERS), C.BEV_SIZE_PX, C.BEV_SIZE_PX), np.uint8)
    crops_at(regions, x, y, yaw, states, out=out)
    if route_xy is not None:
        for k, region in enumerate(regions):
            layer = out[k, region.layers.index("route")]
            layer[:] = 0
            draw_route_layer(layer, route_xy, x[k], y[k], yaw[k], region.resolution_mpp)
    return out


def _old_draw_route_layer(layer, route_xy, x_m, y_m, yaw_rad, resolution_mpp):
    """The route layer as it was drawn: through shapely LineStrings and ``draw_geometries``."""
    near = np.hypot(route_xy[:, 0] - x_m, route_xy[:, 1] - y_m) < 40.0
    near = near | np.roll(near, 1) | np.roll(near, -1)
    if near.sum() < 2:
        return
    ex, ey = to_local(route_xy[near, 0], route_xy[near, 1], x_m, y_m, yaw_rad)
    px = np.stack([CROP_CENTER_PX - ey / resolution_mpp, CROP_CENTER_PX - ex / resolution_mpp], axis=1)
    width = max(1, int(round(ROUTE_WIDTH_M / resolution_mpp)))
    runs = np.split(px, np.flatnonzero(np.diff(np.flatnonzero(near)) > 1) + 1)
    draw_geometries(layer, [shapely.linestrings(r) for r in runs if len(r) >= 2], lambda q: q, width, 0)


def _interleaved(fns: dict, n: int, repeats: int = REPEATS) -> tuple[dict, dict]:
    """(median, best) ms per crop of each ``fns`` entry over ``repeats`` rounds, every method once per round.

    On a loaded machine the best round is the steadier estimate of a method's own cost."""
    runs = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            runs[k].append((time.perf_counter() - t) / n * 1e3)
    return {k: float(np.median(v)) for k, v in runs.items()}, {k: float(np.min(v)) for k, v in runs.items()}


def _bev_crops(region, x, y, yaw) -> dict:
    """Old vs new crop paths, all 13 layers, same poses, interleaved rounds (see the module docstring)."""
    import torch

    from mdnex.io.torch_dataset import _unpack_words_ops, unpack_words_torch

    torch.set_num_threads(1)
    n, n_layers = len(x), len(region.layers)
    lanes = list(region.signal_lane_ids)
    states = [{lane: ("red", "green", "yellow")[(t + j) % 3] for j, lane in enumerate(lanes)} for t in range(n)]
    words = region.crops_words(x, y, yaw, states)
    # correctness first: every new path equals the old one bit for bit
    assert np.array_equal(words, _old_crops_words(region, x, y, yaw, states))
    assert np.array_equal(region.crops(x, y, yaw, states), _old_crops(region, x, y, yaw, states))
    assert encode_words_batch(words, n_layers) == [encode_bev(_old_unpack(w, n_layers)) for w in words]

    def torch_unpack(fn=unpack_words_torch):  # a training batch at a time; on CPU tensors: the numpy path
        for a in range(0, n, TORCH_BATCH):
            fn(torch.from_numpy(words[a:a + TORCH_BATCH].view(np.int16)), n_layers)

    assert np.array_equal(unpack_words_torch(torch.from_numpy(words[:4].view(np.int16)), n_layers).numpy(),
                          _old_unpack(words[:4], n_layers))
    # simulator: SIM_EPISODES episodes (the region, shared), each at its own pose of the track per step
    b = SIM_EPISODES
    regions = [region] * b
    steps = n // b  # N_POSES is a multiple of SIM_EPISODES: every method times n crops
    order = np.arange(steps * b).reshape(b, steps).T  # step s: poses s, steps + s, ...

    route_xy = np.column_stack([x, y])  # the navigation route: here the track itself

    def sim(step_fn, route=None):
        for s in range(steps):
            q = order[s]
            step_fn(regions, x[q], y[q], yaw[q], [states[i] for i in q], route)

    layer = np.zeros((C.BEV_SIZE_PX, C.BEV_SIZE_PX), np.uint8)

    def route_redraw(draw):
        for t in range(n):
            layer[:] = 0
            draw(layer, route_xy, x[t], y[t], yaw[t], region.resolution_mpp)

    for s in range(steps):
        q = order[s]
        args = (regions, x[q], y[q], yaw[q], [states[i] for i in q])
        assert np.array_equal(_new_sim_step(*args), _old_sim_step(*args))
        assert np.array_equal(_new_sim_step(*args, route_xy), _old_sim_step(*args, route_xy))
    ms, best = _interleaved({
        "old_packed_words": lambda: _old_crops_words(region, x, y, yaw, states),
        "new_packed_words": lambda: region.crops_words(x, y, yaw, states),
        "old_blobs": lambda: [encode_bev(_old_unpack(w, n_layers)) for w in _old_crops_words(region, x, y, yaw,
                                                                                             states)],
        "new_blobs": lambda: encode_words_batch(region.crops_words(x, y, yaw, states), n_layers),
        "old_uint8_layers": lambda: _old_crops(region, x, y, yaw, states),
        "new_uint8_layers": lambda: region.crops(x, y, yaw, states),
        "new_packed_words_then_torch_unpack": lambda: (region.crops_words(x, y, yaw, states), torch_unpack()),
        "unpack_only_old": lambda: [_old_unpack(w, n_layers) for w in words],
        "unpack_only_new": lambda: [unpack_layers(w, n_layers) for w in words],
        "unpack_only_torch_cpu": torch_unpack,
        "unpack_only_torch_ops_cpu": lambda: torch_unpack(_unpack_words_ops),  # the device path, run on CPU
        "old_sim_step": lambda: sim(_old_sim_step),
        "new_sim_step": lambda: sim(_new_sim_step),
        "old_sim_step_with_route": lambda: sim(_old_sim_step, route_xy),
        "new_sim_step_with_route": lambda: sim(_new_sim_step, route_xy),
        "old_route_redraw": lambda: route_redraw(_old_draw_route_layer),
        "new_route_redraw": lambda: route_redraw(draw_route_layer),
    }, n, repeats=7)
    rate = {k: round(1e3 / v) for k, v in ms.items()}
    rate_best = {k: round(1e3 / v) for k, v in best.items()}
    pairs = [("packed_words", "old_packed_words", "new_packed_words"), ("blobs", "old_blobs", "new_blobs"),
             ("uint8_layers", "old_uint8_layers", "new_uint8_layers"),
             ("uint8_layers_vs_packed_plus_torch_unpack", "old_uint8_layers", "new_packed_words_then_torch_unpack"),
             ("unpack_only", "unpack_only_old", "unpack_only_new"), ("sim_step", "old_sim_step", "new_sim_step"),
             ("sim_step_with_route", "old_sim_step_with_route", "new_sim_step_with_route"),
             ("route_redraw", "old_route_redraw", "new_route_redraw")]
    return {"layers": n_layers, "crops": n, "sim_episodes_per_step": b, "torch_batch": TORCH_BATCH,
            "signal_lanes": len(lanes), "thin_polygons": 0 if region.polygons is None else len(region.polygons),
            "ms_per_crop": {k: round(v, 4) for k, v in ms.items()}, "crops_per_s_per_core": rate,
            "crops_per_s_per_core_best_round": rate_best,
            "new_over_old": {name: round(ms[old] / ms[new], 2) for name, old, new in pairs},
            "new_over_old_best_round": {name: round(best[old] / best[new], 2) for name, old, new in pairs},
            "identical_to_old": True,
            "new_at_least_10k_per_s_best_round": {k: v >= 10_000 for k, v in rate_best.items()
                                                  if k.startswith("new_")}}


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
    bev_crops = _bev_crops(region, x, y, yaw)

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
        "bev_crops": bev_crops,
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
