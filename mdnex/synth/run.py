"""``synthesize``: generate the embedded procedural world as raw nuScenes and Waymo files."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2

from mdnex.constants import DEFAULT_REAR_AXLE_TO_CENTER_M as REAR_AXLE_TO_CENTER_M
from mdnex.errors import MdnexError
from mdnex.parallel import run_items
from mdnex.paths import SYNTH_MANIFEST
from mdnex.synth import bddx_writer
from mdnex.synth.fileio import ensure_dir, write_json
from mdnex.synth.nuscenes_writer import HEIGHT as NUS_HEIGHT
from mdnex.synth.nuscenes_writer import JPEG_QUALITY as NUS_JPEG_QUALITY
from mdnex.synth.nuscenes_writer import WIDTH as NUS_WIDTH
from mdnex.synth.nuscenes_writer import NuScenesWriter, scene_numbers
from mdnex.synth.scene import generate, scene_specs, town_for
from mdnex.synth.waymo_writer import (
    FRONT_H,
    FRONT_W,
    MAP_OFFSET_M,
    SDC_REAR_TO_CENTER_M,
    SDC_SIZE_M,
    SDC_WHEELBASE_M,
    WaymoWriter,
)
from mdnex.synth.waymo_writer import JPEG_QUALITY as WAYMO_JPEG_QUALITY

FORMATS = ("nuscenes", "waymo", "bddx")
DEFAULT_FORMATS = ("nuscenes", "waymo")
"""``bddx`` (mdnex.synth.bddx_writer) is opt-in: its video rendering would slow every default run."""
NUSCENES_WHEELBASE_M = 2.588
T_BASE_US = {"nuscenes": 1_533_100_000_000_000, "waymo_segment": 1_553_700_000_000_000,
             "womd": 1_560_000_000_000_000}
SEGMENT_S = 20.0
SCENARIO_S = 9.0      # 91 steps at 10 Hz


@dataclass(frozen=True)
class SynthConfig:
    """What to generate: scenes per product, seed, formats; ``render`` off skips the camera images."""

    scenes: int = 24
    seed: int = 0
    formats: tuple = DEFAULT_FORMATS
    render: bool = True
    segment_s: float = SEGMENT_S      # nuScenes scene / Waymo perception segment length [s]
    scenario_s: float = SCENARIO_S    # WOMD scenario span [s] (91 steps)

    def __post_init__(self) -> None:
        if self.scenes < 1:
            raise ValueError("scenes must be >= 1")
        if not (1.0 <= self.segment_s <= 60.0 and 1.0 <= self.scenario_s <= 60.0):
            raise ValueError("segment_s and scenario_s must lie in [1, 60] s")
        if not self.formats or any(f not in FORMATS for f in self.formats):
            raise ValueError(f"formats must be a non-empty subset of {FORMATS}")
        if self.seed < 0:
            raise ValueError("seed must be >= 0")


def _work(item: tuple):
    """One scene of one product, run in-process or in a worker; returns what the merge step needs."""
    kind, spec, number, out, seed, render, n_steps = item
    cv2.setNumThreads(1)
    town = town_for(spec.location, seed)
    if kind == "bddx":

        return bddx_writer.clip_part(generate(spec, town, bddx_writer.WHEELBASE_M), out / "bddx", seed, render)
    if kind == "nuscenes":
        g = generate(spec, town, NUSCENES_WHEELBASE_M)
        w = NuScenesWriter(out / "nuscenes", seed, render)
        w.add_scene(g, number)
        part = w.part()
        part["render_ref"] = (f"scene-{number:04d}", render_reference(kind, g, seed, render))
        return part
    ego = (SDC_SIZE_M[0], SDC_SIZE_M[1], SDC_REAR_TO_CENTER_M)
    g = generate(spec, town, SDC_WHEELBASE_M, ego_size=ego)
    w = WaymoWriter(out / "waymo", seed, render)
    part = w.segment_part(g) if kind == "waymo" else w.scenario_part(g, n_steps)
    part["render_ref"] = (part["name"] if kind == "waymo" else part["id"], render_reference(kind, g, seed, render))
    return part


RENDER_PRODUCTS = {"nuscenes": "nuscenes", "waymo": "waymo_segment", "womd": "womd"}
RENDER_BLOCK = "render"
"""Key of the per-scene render references in ``synth.json`` (``scenes`` is the scene count)."""


def render_reference(kind: str, g, seed: int, render: bool) -> dict:
    """What a renderer needs to redraw a scene's front camera: its entry in ``synth.json["render"]``.

    The town is rebuilt from (location, seed); conditions, the scene clock (``t0_us``: scene time 0
    on the product's clock) and the signal clock shift are the scene's; ``map_offset_m`` is the
    source frame minus the town frame; ``camera`` is None where the product has no images.
    """
    spec, sim = g.spec, g.sim
    if kind == "nuscenes":
        veh = "n015" if spec.location.startswith("singapore") else "n008"
        vehicle = {"name": veh, "wheelbase_m": NUSCENES_WHEELBASE_M, "rear_axle_to_center_m": REAR_AXLE_TO_CENTER_M}
        cam = {"name": "CAM_FRONT", "width_px": NUS_WIDTH, "height_px": NUS_HEIGHT, "jpeg_quality": NUS_JPEG_QUALITY}
        offset = [0.0, 0.0]
    else:
        vehicle = {"name": "sdc", "wheelbase_m": SDC_WHEELBASE_M, "rear_axle_to_center_m": SDC_REAR_TO_CENTER_M}
        cam = ({"name": "FRONT", "width_px": FRONT_W, "height_px": FRONT_H, "jpeg_quality": WAYMO_JPEG_QUALITY}
               if kind == "waymo" else None)
        offset = [float(v) for v in MAP_OFFSET_M]
    return {"product": RENDER_PRODUCTS[kind], "scene": spec.name, "location": spec.location, "seed": int(seed),
            "weather": spec.weather, "time_of_day": spec.time_of_day, "t0_us": int(spec.t0_us),
            "duration_s": float(spec.duration_s), "signal_clock_s": float(sim.signal_clock_s),
            "n_tracks": len(sim.tracks), "vehicle": vehicle, "camera": cam if render else None,
            "map_offset_m": offset}


def synthesize(out: Path, cfg: SynthConfig, progress=None, workers: int = 1) -> dict:
    """Write ``out/nuscenes`` and/or ``out/waymo``; returns a summary (counts, bytes, seconds).

    ``workers`` > 1 spreads scenes over processes; the files are identical for any worker count.
    """
    out = ensure_dir(Path(out))
    cv2.setNumThreads(1)
    summary: dict = {"seed": cfg.seed, "scenes": cfg.scenes, "formats": list(cfg.formats)}
    if not (out / SYNTH_MANIFEST).exists():  # marks the folder as ours from the start (an interrupted run resumes)
        write_json(out / SYNTH_MANIFEST, dict(summary, complete=False), indent=2)
    tick = progress or (lambda *a: None)
    n_steps = int(round(cfg.scenario_s * 10)) + 1
    items = []
    if "nuscenes" in cfg.formats:
        specs = scene_specs("nuscenes", cfg.scenes, cfg.seed, cfg.segment_s, T_BASE_US["nuscenes"])
        items += [("nuscenes", sp, num, out, cfg.seed, cfg.render, n_steps)
                  for sp, num in zip(specs, scene_numbers(cfg.scenes))]
    if "waymo" in cfg.formats:
        items += [("waymo", sp, None, out, cfg.seed, cfg.render, n_steps) for sp in
                  scene_specs("waymo_segment", cfg.scenes, cfg.seed, cfg.segment_s, T_BASE_US["waymo_segment"])]
        items += [("womd", sp, None, out, cfg.seed, cfg.render, n_steps) for sp in
                  scene_specs("womd", cfg.scenes, cfg.seed, cfg.scenario_s, T_BASE_US["womd"])]
    if "bddx" in cfg.formats:

        items += [("bddx", sp, None, out, cfg.seed, cfg.render, n_steps)
                  for sp in bddx_writer.scene_specs(cfg.scenes, cfg.seed, cfg.segment_s)]
    t0 = time.perf_counter()
    results: dict = {}
    for item, res in run_items(_work, items, workers=workers):
        if isinstance(res, MdnexError):
            raise res
        if isinstance(res, Exception):
            raise MdnexError(item[1].name, f"generation failed: {type(res).__name__}: {res}") from res
        results[(item[0], item[1].index)] = res
        tick(item[0], item[1].name)
    gen_s = time.perf_counter() - t0
    if "nuscenes" in cfg.formats:
        t = time.perf_counter()
        w = NuScenesWriter(out / "nuscenes", cfg.seed, cfg.render)
        for i in range(cfg.scenes):
            w.merge(results[("nuscenes", i)])
        summary["nuscenes"] = {"bytes": w.close(), "seconds": round(time.perf_counter() - t, 2)}
    if "waymo" in cfg.formats:
        t = time.perf_counter()
        w = WaymoWriter(out / "waymo", cfg.seed, cfg.render)
        for i in range(cfg.scenes):
            w.merge_segment(results[("waymo", i)])
        w.write_shards([results[("womd", i)] for i in range(cfg.scenes)])
        summary["waymo"] = {"bytes": w.close(), "segments": len(w.segments), "scenarios": cfg.scenes,
                            "seconds": round(time.perf_counter() - t, 2)}
    if "bddx" in cfg.formats:
        t = time.perf_counter()
        summary["bddx"] = {"bytes": bddx_writer.merge(out / "bddx", [results[("bddx", i)] for i in range(cfg.scenes)],
                                                      cfg.seed), "clips": cfg.scenes,
                           "seconds": round(time.perf_counter() - t, 2)}
    summary["generate_seconds"] = round(gen_s, 2)
    # per scene, keyed by the converters' source id: what a closed-loop renderer needs
    summary[RENDER_BLOCK] = dict(sorted(res["render_ref"] for res in results.values() if "render_ref" in res))
    # timings stay out of the file so that a seed gives byte-identical output
    write_json(out / SYNTH_MANIFEST, _strip_seconds(summary), indent=2)
    return summary


def _strip_seconds(d):
    if isinstance(d, dict):
        return {k: _strip_seconds(v) for k, v in d.items() if "seconds" not in k}
    return d


__all__ = ["synthesize", "SynthConfig", "FORMATS", "DEFAULT_FORMATS", "MdnexError"]
