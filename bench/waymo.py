"""Waymo converter throughput on the real sample files.

Figures: CRC32C MB/s (the compiled ``google-crc32c`` in use vs the numpy fallback lanes vs the
scalar table loop, with zlib's native CRC-32 as the speed reference; ``numpy_framing`` repeats
the framing check with the fallback forced), records/s decoded (Scenario, perception Frame, tf.Example), episodes/s
converted per core (decode + assemble + BEV + write), bytes per episode on disk, and the
peak RSS of a conversion process vs the number of input files.

Anchor: the FRONT JPEG decode (1920x1280) of ``perf-anchors.md`` (13.7 ms steady state),
measured here in the same run so the machine's speed can be compared.
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

REALDATA = Path(os.environ.get("MDNEX_REALDATA", Path(__file__).resolve().parents[2] / "shared" / "realdata"))
JPEG_ANCHOR_MS = 13.7


def _median_s(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _crc(payload: bytes) -> dict:
    from mdnex.io import tfrecord as tr

    small = payload[: 1 << 18]
    vec = _median_s(lambda: tr._crc32c_pure(payload), 5)
    scalar = _median_s(lambda: tr._crc_scalar(small, 0xFFFFFFFF), 3) * len(payload) / len(small)
    native = _median_s(lambda: zlib.crc32(payload), 20)
    mb = len(payload) / 1e6
    out = {"backend_in_use": tr.CRC_BACKEND, "numpy_mb_s": round(mb / vec, 1),
           "scalar_loop_mb_s": round(mb / scalar, 2), "zlib_crc32_native_mb_s": round(mb / native, 1),
           "numpy_vs_scalar": round(scalar / vec, 1), "native_vs_numpy": round(vec / native, 1)}
    if tr._NATIVE is not None:
        comp = _median_s(lambda: tr.crc32c(payload), 20)
        out["compiled_crc32c_mb_s"] = round(mb / comp, 1)
        out["compiled_vs_numpy"] = round(vec / comp, 1)
        out["compiled_equals_numpy"] = tr.crc32c(payload) == tr._crc32c_pure(payload)
    return out


def _framing(payload: bytes) -> dict:
    """Write + verified read of a 64-record TFRecord file of ``payload``: compiled CRC32C vs numpy fallback."""
    from mdnex.io import tfrecord as tr

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "x.tfrecord"

        def run():
            tr.write_records(path, [payload] * 64)
            tr.read_records(path)

        out = {"records": 64, "record_bytes": len(payload)}
        saved = tr._NATIVE
        for name in ("native", "numpy"):
            if name == "native" and saved is None:
                continue
            tr._NATIVE = saved if name == "native" else None
            try:
                out[f"{name}_write_read_s"] = round(_median_s(run, 3), 4)
            finally:
                tr._NATIVE = saved
        if "native_write_read_s" in out:
            out["native_vs_numpy"] = round(out["numpy_write_read_s"] / out["native_write_read_s"], 1)
    return out


def _decode(scn: bytes, frame: bytes) -> dict:
    from mdnex.converters.waymo.perception import frame_contents
    from mdnex.converters.waymo.scenario import scenario_to_log
    from mdnex.converters.waymo.tfexample import example_to_log, scenario_to_example
    from mdnex.io import waymo_protos as wp

    parse_s = _median_s(lambda: wp.Scenario.FromString(scn), 7)
    full_s = _median_s(lambda: scenario_to_log(wp.Scenario.FromString(scn), "bench", payload=scn), 5)
    msg_s = _median_s(lambda: scenario_to_log(wp.Scenario.FromString(scn), "bench"), 5)
    ex = scenario_to_example(wp.Scenario.FromString(scn)).SerializeToString()
    ex_s = _median_s(lambda: example_to_log(wp.Example.FromString(ex), "bench"), 5)
    fr_s = _median_s(lambda: frame_contents(wp.Frame.FromString(frame), "bench"), 7)
    return {"scenario_parse_records_s": round(1 / parse_s, 1), "scenario_decode_records_s": round(1 / full_s, 2),
            "scenario_decode_message_path_records_s": round(1 / msg_s, 2),
            "fast_vs_message_path": round(msg_s / full_s, 2),
            "tf_example_decode_records_s": round(1 / ex_s, 2), "frame_decode_records_s": round(1 / fr_s, 1),
            "scenario_parse_mb_s": round(len(scn) / 1e6 / parse_s, 1)}


def _convert(tmp: Path, path: Path) -> dict:
    from mdnex.converters.waymo.convert import convert_item, plan_items

    item = plan_items([str(path)])[0]
    times = []
    for k in range(3):
        out = tmp / f"conv{k}"
        t = time.perf_counter()
        convert_item(item, str(out), "bench", None, None)
        times.append(time.perf_counter() - t)
    ep_dir = next((tmp / "conv0" / "episodes").iterdir())
    size = sum(p.stat().st_size for p in ep_dir.rglob("*") if p.is_file())
    per_table = {p.stem: p.stat().st_size for p in ep_dir.iterdir() if p.is_file()}
    return {"episodes_s_per_core": round(1 / statistics.median(times), 2),
            "bytes_per_episode": size, "bytes_per_frame": size // 91, "bytes_by_file": per_table}


_RSS_CHILD = """
import resource, sys
from mdnex.converters.waymo.convert import convert_waymo
s = convert_waymo(sys.argv[2:], sys.argv[1])
assert not s.failed, s.failed
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def _rss(tmp: Path, src: Path, counts=(1, 2, 4)) -> dict:
    """Peak RSS of a fresh conversion process over n files, each a distinct copy of the real scenario."""
    from mdnex.io import tfrecord
    from mdnex.io import waymo_protos as wp

    base = wp.Scenario.FromString(tfrecord.read_records(src)[0])
    out = {}
    for n in counts:
        d = tmp / f"in{n}"
        d.mkdir()
        files = []
        for i in range(n):
            f = d / f"scenario_{i}.tfrecord"
            sc = wp.Scenario()
            sc.CopyFrom(base)
            sc.scenario_id = f"{base.scenario_id}-{i}"
            tfrecord.write_records(f, [sc.SerializeToString()])
            files.append(str(f))
        t = time.perf_counter()
        res = subprocess.run([sys.executable, "-c", _RSS_CHILD, str(tmp / f"rss{n}")] + files,
                             capture_output=True, text=True, check=True)
        out[str(n)] = {"peak_rss_mb": round(int(res.stdout.split()[-1]) / 1024, 1),
                       "wall_s": round(time.perf_counter() - t, 2)}
    return out


def _jpeg_anchor() -> dict:
    buf = np.frombuffer((REALDATA / "waymo" / "front.jpg").read_bytes(), np.uint8)
    cv2.setNumThreads(1)
    cv2.imdecode(buf, cv2.IMREAD_COLOR)
    ms = _median_s(lambda: cv2.imdecode(buf, cv2.IMREAD_COLOR), 15) * 1e3
    return {"measured_ms": round(ms, 2), "anchor_ms": JPEG_ANCHOR_MS,
            "measured_vs_anchor": round(ms / JPEG_ANCHOR_MS, 2)}


def main() -> dict:
    from mdnex.io import tfrecord

    scn_path = REALDATA / "waymo" / "womd_scenario_input.tfrecord"
    scn = tfrecord.read_records(scn_path)[0]
    frame = tfrecord.read_records(REALDATA / "waymo" / "pvps_data_one_frame.tfrecord")[0]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        result = {
            "crc32c": _crc(frame),
            "tfrecord_framing": _framing(frame),
            "decode": _decode(scn, frame),
            "convert_scenario": _convert(tmp, scn_path),
            "peak_rss_vs_input_files": _rss(tmp, scn_path),
            "jpeg_decode_anchor_front_1920x1280": _jpeg_anchor(),
        }
    result["self_peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return result
