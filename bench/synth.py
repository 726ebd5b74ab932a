"""``mdnex synth`` cost: seconds and bytes per scene for each product, and where the time goes.

Runs ``synthesize`` on a few scenes per product (default 2; ``python -m bench synth N``) into a
temporary folder, single-threaded OpenCV, and reports per scene: CPU seconds (process time, the
one-core cost) and wall seconds, bytes on disk per product, plus per-frame render and JPEG-encode
times and the traffic-simulation time. The default set (24 scenes per product) is extrapolated
linearly (cost is linear in ``--scenes``).

Anchor: OpenCV decode of the real nuScenes CAM_FRONT JPEG (1600x900), 6.4 ms steady state in
``perf-anchors.md``, measured (CPU time) in the same run so figures from different machines can be compared.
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
DECODE_ANCHOR_MS = 6.4
DEFAULT_SCENES = 24


def _median_ms(fn, repeat: int, clock=time.perf_counter) -> float:
    out = []
    for _ in range(repeat):
        t = clock()
        fn()
        out.append(clock() - t)
    return statistics.median(out) * 1e3


def _dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _parts() -> dict:
    from mdnex.synth.nuscenes_writer import camera
    from mdnex.synth.scene import generate, scene_specs, town_for
    from mdnex.synth.camera import Renderer, static_scene
    from mdnex.synth.snapshot import render_frame
    from mdnex.synth.waymo_writer import front_camera

    spec = scene_specs("nuscenes", 1, 0, 20.0, 1_533_100_000_000_000)[0]
    town = town_for(spec.location, 0)
    t = time.process_time()
    g = generate(spec, town, 2.588, tries=1)
    sim_s = time.process_time() - t
    static = static_scene(town, 0)
    out = {"simulate_20s_scene_cpu_s": round(sim_s, 3)}
    for name, cam in (("nuscenes_1600x900", camera()), ("waymo_1920x1280", front_camera())):
        r = Renderer(static, cam)
        ts = np.linspace(0, 19.0, 12)
        t = time.process_time()
        for x in ts:
            render_frame(r, g.sim, float(x))
        render_ms = (time.process_time() - t) / len(ts) * 1e3
        img = render_frame(r, g.sim, 10.0).copy()
        enc = _median_ms(lambda: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80]), 7, time.process_time)
        size = len(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1])
        out[name] = {"render_ms": round(render_ms, 2), "jpeg_encode_ms": round(enc, 2), "jpeg_bytes": size}
    return out


def main(argv=()) -> dict:
    from mdnex.synth.run import SynthConfig, synthesize

    n = int(argv[0]) if argv else 2
    cv2.setNumThreads(1)
    anchor = REALDATA / "nuscenes" / "samples" / "CAM_FRONT" / \
        "n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
    res: dict = {"scenes_per_product": n}
    if anchor.is_file():
        buf = np.frombuffer(anchor.read_bytes(), np.uint8)
        dec = _median_ms(lambda: cv2.imdecode(buf, cv2.IMREAD_COLOR), 15, time.process_time)
        res["anchor"] = {"name": "real CAM_FRONT JPEG decode 1600x900", "reference_ms": DECODE_ANCHOR_MS,
                         "measured_ms": round(dec, 2), "machine_vs_reference": round(dec / DECODE_ANCHOR_MS, 2)}
    res["parts"] = _parts()
    if "anchor" in res:
        dec = res["anchor"]["measured_ms"]
        for k in ("nuscenes_1600x900", "waymo_1920x1280"):
            res["parts"][k]["render_vs_anchor_decode"] = round(res["parts"][k]["render_ms"] / dec, 2)
    with tempfile.TemporaryDirectory() as tmp:
        per = {}
        for fmt in ("nuscenes", "waymo"):
            out = Path(tmp) / fmt
            t, c = time.perf_counter(), time.process_time()
            summary = synthesize(out, SynthConfig(scenes=n, seed=0, formats=(fmt,)))
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            disk = _dir_bytes(out / fmt)
            entry = {"cpu_s_per_scene": round(cpu / n, 2), "wall_s_per_scene": round(wall / n, 2),
                     "bytes_per_scene": int(disk / n), "bytes_by_part": summary[fmt]["bytes"],
                     "default_set_cpu_s_estimate": round(cpu / n * DEFAULT_SCENES, 1)}
            if fmt == "waymo":
                scen = sum(f.stat().st_size for f in (out / "waymo" / "scenario").iterdir())
                perc = sum(f.stat().st_size for f in (out / "waymo" / "perception").iterdir())
                entry["bytes_per_perception_segment"] = int(perc / n)
                entry["bytes_per_womd_scenario"] = int(scen / n)
            per[fmt] = entry
        res["products"] = per
        res["default_set_cpu_s_estimate"] = round(sum(v["default_set_cpu_s_estimate"] for v in per.values()), 1)
        res["budget_s"] = 120
    return res
