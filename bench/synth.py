"""``mdnex synth`` cost: seconds and bytes per scene for each product, and where the time goes.

Runs ``synthesize`` on a few scenes per product (default 2; ``python -m bench synth N``) into a
temporary folder, single-threaded OpenCV, and reports per scene: CPU seconds (process time, the
one-core cost) and wall seconds, bytes on disk per product, plus per-frame render and JPEG-encode
times and the traffic-simulation time. The default set (24 scenes per product) is extrapolated
linearly (cost is linear in ``--scenes``).

The Waymo product (TFRecord framing, masked CRC32C per record) then runs twice more in the same
process, caches warm: with the numpy fallback forced (``waymo_numpy_crc``) and with the compiled
CRC32C (``waymo_native_crc_rerun``); all output trees must be byte-identical
(``crc_backends_identical_output``). ``crc_cost`` isolates the framing CRCs: both backends over
the records written. ``--crc native`` or ``--crc numpy`` runs the first pass only, with that backend.

Anchor: OpenCV decode of the real nuScenes CAM_FRONT JPEG (1600x900), 6.4 ms steady state in
``perf-anchors.md``, measured (CPU time) in the same run so figures from different machines can be compared.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import statistics
import struct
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


def _tree_digest(root: Path) -> str:
    """sha256 over the relative paths and bytes of all files under ``root``."""
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


@contextlib.contextmanager
def _crc_backend(name: str):
    """Run with the compiled CRC32C (``native``, as installed) or the numpy fallback forced (``numpy``)."""
    from mdnex.io import tfrecord as tr

    saved = tr._NATIVE
    if name == "numpy":
        tr._NATIVE = None
    try:
        yield
    finally:
        tr._NATIVE = saved


def _parts() -> dict:
    from mdnex.synth.camera import Renderer, static_scene
    from mdnex.synth.nuscenes_writer import camera
    from mdnex.synth.scene import generate, scene_specs, town_for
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


def _crc_cost(root: Path, n: int) -> dict:
    """CPU seconds per scene that framing the Waymo product's records costs (the writer's two
    masked CRC32C per record: 8 length bytes and the payload), per backend, on the files written."""
    from mdnex.io import tfrecord as tr

    payloads = [p for f in sorted(root.rglob("*.tfrecord*")) for p in tr.read_records(f, verify=False)]
    heads = [struct.pack("<Q", len(p)) for p in payloads]
    out = {"records_per_scene": round(len(payloads) / n, 1),
           "record_mb_per_scene": round(sum(map(len, payloads)) / n / 1e6, 2)}
    for name in ("native", "numpy"):
        if name == "native" and tr._NATIVE is None:
            continue
        with _crc_backend(name):
            t = time.process_time()
            for h, p in zip(heads, payloads):
                tr.masked_crc32c(h)
                tr.masked_crc32c(p)
            out[f"{name}_crc_cpu_s_per_scene"] = round((time.process_time() - t) / n, 3)
    if "native_crc_cpu_s_per_scene" in out:
        native = max(out["native_crc_cpu_s_per_scene"], 1e-6)
        out["numpy_vs_native"] = round(out["numpy_crc_cpu_s_per_scene"] / native, 1)
        out["default_set_crc_cpu_s_numpy"] = round(out["numpy_crc_cpu_s_per_scene"] * DEFAULT_SCENES, 1)
        out["default_set_crc_cpu_s_native"] = round(out["native_crc_cpu_s_per_scene"] * DEFAULT_SCENES, 2)
    return out


def _product(tmp: Path, fmt: str, n: int, crc: str, tag: str = "") -> tuple[dict, str]:
    from mdnex.synth.run import SynthConfig, synthesize

    out = Path(tmp) / f"{fmt}-{crc}{tag}"
    with _crc_backend(crc):
        t, c = time.perf_counter(), time.process_time()
        summary = synthesize(out, SynthConfig(scenes=n, seed=0, formats=(fmt,)))
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    disk = _dir_bytes(out / fmt)
    entry = {"crc_backend": crc, "cpu_s_per_scene": round(cpu / n, 2), "wall_s_per_scene": round(wall / n, 2),
             "bytes_per_scene": int(disk / n), "bytes_by_part": summary[fmt]["bytes"],
             "default_set_cpu_s_estimate": round(cpu / n * DEFAULT_SCENES, 1)}
    if fmt == "waymo":
        scen = sum(f.stat().st_size for f in (out / "waymo" / "scenario").iterdir())
        perc = sum(f.stat().st_size for f in (out / "waymo" / "perception").iterdir())
        entry["bytes_per_perception_segment"] = int(perc / n)
        entry["bytes_per_womd_scenario"] = int(scen / n)
    if fmt == "waymo":
        entry["crc_cost"] = _crc_cost(out / fmt, n)
    return entry, _tree_digest(out / fmt)


def main(argv=()) -> dict:
    from mdnex.io import tfrecord as tr

    argv = list(argv)
    crc = "both"
    if "--crc" in argv:
        k = argv.index("--crc")
        crc = argv[k + 1] if k + 1 < len(argv) else ""
        del argv[k:k + 2]
        if crc not in ("native", "numpy", "both"):
            raise SystemExit("bench synth: --crc takes native, numpy or both")
    if crc == "both" and tr.CRC_BACKEND != "native":
        crc = "numpy"  # no compiled CRC32C installed: only the fallback can run
    n = int(argv[0]) if argv else 2
    cv2.setNumThreads(1)
    anchor = REALDATA / "nuscenes" / "samples" / "CAM_FRONT" / \
        "n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
    res: dict = {"scenes_per_product": n, "crc_backend_installed": tr.CRC_BACKEND}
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
    main_crc = "native" if crc == "both" else crc
    with tempfile.TemporaryDirectory() as tmp:
        per = {}
        for fmt in ("nuscenes", "waymo"):
            per[fmt], digest = _product(Path(tmp), fmt, n, main_crc)
        res["products"] = per
        res["default_set_cpu_s_estimate"] = round(sum(v["default_set_cpu_s_estimate"] for v in per.values()), 1)
        res["budget_s"] = 120
        if crc == "both":
            # A/B on equal footing: both after the runs above (caches warm), fallback first
            alt, alt_digest = _product(Path(tmp), "waymo", n, "numpy")
            ab, ab_digest = _product(Path(tmp), "waymo", n, "native", tag="ab")
            res["waymo_numpy_crc"] = alt
            res["waymo_native_crc_rerun"] = ab
            res["crc_backends_identical_output"] = alt_digest == digest == ab_digest
            saved = alt["cpu_s_per_scene"] - ab["cpu_s_per_scene"]
            res["crc_native_vs_numpy"] = {
                "waymo_cpu_s_per_scene_numpy": alt["cpu_s_per_scene"],
                "waymo_cpu_s_per_scene_native": ab["cpu_s_per_scene"],
                "waymo_speedup": round(alt["cpu_s_per_scene"] / ab["cpu_s_per_scene"], 2),
                "default_set_cpu_s_saved_estimate": round(saved * DEFAULT_SCENES, 1),
                "crc_only_default_set_cpu_s_numpy": ab["crc_cost"].get("default_set_crc_cpu_s_numpy"),
                "crc_only_default_set_cpu_s_native": ab["crc_cost"].get("default_set_crc_cpu_s_native"),
                "crc_only_numpy_vs_native": ab["crc_cost"].get("numpy_vs_native")}
    return res
