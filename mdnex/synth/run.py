"""``synthesize``: generate the embedded procedural world as raw nuScenes and Waymo files."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2

from mdnex.errors import MdnexError
from mdnex.synth.fileio import ensure_dir, write_json
from mdnex.synth.nuscenes_writer import NuScenesWriter, scene_numbers
from mdnex.synth.scene import generate, scene_specs, town_for
from mdnex.synth.waymo_writer import SDC_REAR_TO_CENTER_M, SDC_SIZE_M, SDC_WHEELBASE_M, WaymoWriter

FORMATS = ("nuscenes", "waymo")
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
    formats: tuple = FORMATS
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


def synthesize(out: Path, cfg: SynthConfig, progress=None) -> dict:
    """Write ``out/nuscenes`` and/or ``out/waymo``; returns a summary (counts, bytes, seconds)."""
    out = ensure_dir(Path(out))
    cv2.setNumThreads(1)
    summary: dict = {"seed": cfg.seed, "scenes": cfg.scenes, "formats": list(cfg.formats)}
    tick = progress or (lambda *a: None)
    if "nuscenes" in cfg.formats:
        t = time.perf_counter()
        w = NuScenesWriter(out / "nuscenes", cfg.seed, cfg.render)
        for spec, num in zip(scene_specs("nuscenes", cfg.scenes, cfg.seed, cfg.segment_s, T_BASE_US["nuscenes"]),
                             scene_numbers(cfg.scenes)):
            g = generate(spec, town_for(spec.location, cfg.seed), NUSCENES_WHEELBASE_M)
            w.add_scene(g, num)
            tick("nuscenes", spec.name)
        summary["nuscenes"] = {"bytes": w.close(), "seconds": round(time.perf_counter() - t, 2)}
    if "waymo" in cfg.formats:
        t = time.perf_counter()
        w = WaymoWriter(out / "waymo", cfg.seed, cfg.render)
        ego = (SDC_SIZE_M[0], SDC_SIZE_M[1], SDC_REAR_TO_CENTER_M)
        for spec in scene_specs("waymo_segment", cfg.scenes, cfg.seed, cfg.segment_s, T_BASE_US["waymo_segment"]):
            g = generate(spec, town_for(spec.location, cfg.seed), SDC_WHEELBASE_M, ego_size=ego)
            w.add_segment(g)
            tick("waymo", spec.name)
        scen = []
        for spec in scene_specs("womd", cfg.scenes, cfg.seed, cfg.scenario_s, T_BASE_US["womd"]):
            scen.append(generate(spec, town_for(spec.location, cfg.seed), SDC_WHEELBASE_M, ego_size=ego))
            tick("womd", spec.name)
        w.add_scenarios(scen, n_steps=int(round(cfg.scenario_s * 10)) + 1)
        summary["waymo"] = {"bytes": w.close(), "segments": len(w.segments), "scenarios": len(scen),
                            "seconds": round(time.perf_counter() - t, 2)}
    # timings stay out of the file so that a seed gives byte-identical output
    write_json(out / "synth.json", _strip_seconds(summary), indent=2)
    return summary


def _strip_seconds(d):
    if isinstance(d, dict):
        return {k: _strip_seconds(v) for k, v in d.items() if k != "seconds"}
    return d


__all__ = ["synthesize", "SynthConfig", "FORMATS", "MdnexError"]
