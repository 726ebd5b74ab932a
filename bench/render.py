"""Closed-loop rendered camera: frames per second per core at the nuScenes camera resolution.

A one-scene ``mdnex synth`` nuScenes world (6 s) is converted; :class:`mdnex.synth.render.EpisodeRenderer`
then draws the episode's front camera (1600x900) at every logged pose with the logged agents, as
the simulator does each step for a camera-reading model: render, and render + JPEG encode (what a
model receives). Single-threaded OpenCV, CPU (process) time, median of ``REPEATS`` passes.
The one-off cost of rebuilding the town and its render scene (once per location and process) is
reported apart.

Anchor, measured in the same run: OpenCV decode of the logged (synthetic) CAM_FRONT JPEG of the
same frames (the work every camera model does per frame anyway), and, when the real data folder is
present, of the real nuScenes CAM_FRONT JPEG (6.4 ms in ``perf-anchors.md``).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REALDATA = Path(os.environ.get("MDNEX_REALDATA", Path(__file__).resolve().parents[2] / "shared" / "realdata"))
REAL_JPEG = "nuscenes/samples/CAM_FRONT/n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
DECODE_ANCHOR_MS = 6.4
REPEATS = 3


def _per_frame_ms(fn, items, repeat: int = REPEATS) -> float:
    """Median over passes of the CPU time per item [ms]."""
    out = []
    for _ in range(repeat):
        t = time.process_time()
        for it in items:
            fn(it)
        out.append((time.process_time() - t) / len(items))
    return statistics.median(out) * 1e3


def main(argv=()) -> dict:
    import mdnex
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.synth import render as R
    from mdnex.synth.run import SynthConfig, synthesize

    cv2.setNumThreads(1)
    seed = int(argv[0]) if argv else 3
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synthesize(tmp / "raw", SynthConfig(scenes=1, seed=seed, formats=("nuscenes",), segment_s=6.0))
        convert_nuscenes(tmp / "raw" / "nuscenes", "v1.0-synth", tmp / "ds")
        ep = next(iter(mdnex.open_dataset(tmp / "ds")))
        from mdnex.synth import scene as synth_scene

        R._STATIC.clear()
        R._RENDERERS.clear()
        synth_scene._TOWNS.clear()
        t = time.process_time()
        r = R.EpisodeRenderer(ep)   # cold: town, render scene and renderer rebuilt
        build_s = time.process_time() - t
        poses = ep.frames(["x_m", "y_m", "yaw_rad"]).to_numpy(np.float64)
        images = ep.camera_jpeg()
        frames = sorted(images)
        items = [(f, poses[f], *r.logged_agents(f)) for f in frames]
        render_ms = _per_frame_ms(lambda it: r.render(*it), items)
        full_ms = _per_frame_ms(lambda it: r.jpeg(*it), items)
        blobs = [np.frombuffer(images[f], np.uint8) for f in frames]
        dec_ms = _per_frame_ms(lambda b: cv2.imdecode(b, cv2.IMREAD_COLOR), blobs)
        h, w = cv2.imdecode(blobs[0], cv2.IMREAD_COLOR).shape[:2]
        out = {
            "resolution": f"{w}x{h}", "frames": len(frames), "seed": seed,
            "renderer_build_cpu_s": round(build_s, 3),
            "render_ms": round(render_ms, 2), "render_jpeg_ms": round(full_ms, 2),
            "rendered_frames_per_s_per_core": round(1e3 / full_ms, 1),
            "anchor": {"name": "decode of the logged synthetic CAM_FRONT JPEG 1600x900",
                       "measured_ms": round(dec_ms, 2), "decodes_per_s_per_core": round(1e3 / dec_ms, 1),
                       "render_jpeg_vs_decode": round(full_ms / dec_ms, 2)},
        }
    real = REALDATA / REAL_JPEG
    if real.is_file():
        buf = np.frombuffer(real.read_bytes(), np.uint8)
        real_ms = _per_frame_ms(lambda b: cv2.imdecode(b, cv2.IMREAD_COLOR), [buf] * 15)
        out["anchor_real"] = {"name": "decode of the real nuScenes CAM_FRONT JPEG 1600x900",
                              "reference_ms": DECODE_ANCHOR_MS, "measured_ms": round(real_ms, 2),
                              "machine_vs_reference": round(real_ms / DECODE_ANCHOR_MS, 2),
                              "render_jpeg_vs_decode": round(full_ms / real_ms, 2)}
    return out
