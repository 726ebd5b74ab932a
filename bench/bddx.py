"""BDD-X converter figures: CSV parse time, clip conversion throughput, bytes per frame.

``python -m bench bddx [--csv PATH] [--clips N]``: parses the real annotation CSV (``--csv``, else
``$MDNEX_REALDATA/bddx/BDD-X-Annotations_v1.csv`` or ``../shared/realdata/bddx/...``; skipped when
absent), then writes N synthetic BDD-X clips (``mdnex synth --formats bddx``, not timed) and times
``convert_bddx`` on them with one worker: frames/s per core with video decode, JPEG encode, ego
track, labels and the Parquet writes included; bytes per frame of the written episodes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2


def _real_csv(arg: str | None) -> Path | None:
    if arg:
        return Path(arg)
    env = os.environ.get("MDNEX_REALDATA")
    root = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "realdata"
    p = root / "bddx" / "BDD-X-Annotations_v1.csv"
    return p if p.exists() else None


def main(argv: list[str]) -> dict:
    from mdnex.converters.bddx.annotations import read_annotations
    from mdnex.converters.bddx.convert import Inputs, convert_bddx
    from mdnex.synth.run import SynthConfig, synthesize

    ap = argparse.ArgumentParser(prog="python -m bench bddx")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--clips", type=int, default=4)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    out: dict = {}
    csv_path = _real_csv(args.csv)
    if csv_path is not None:
        times = []
        for _ in range(3):
            t = time.perf_counter()
            ann = read_annotations(csv_path)
            times.append(time.perf_counter() - t)
        out["csv"] = {"file": csv_path.name, "bytes": csv_path.stat().st_size, "rows": ann.rows,
                      "clips": len(ann.clips), "actions": ann.n_actions, "parse_s_best_of_3": round(min(times), 3),
                      "rows_per_s": round(ann.rows / min(times))}
    else:
        out["csv"] = "skipped: real BDD-X CSV not found (set MDNEX_REALDATA or pass --csv)"
    with tempfile.TemporaryDirectory() as d:
        raw = Path(d) / "raw"
        t = time.perf_counter()
        synthesize(raw, SynthConfig(scenes=args.clips, seed=0, formats=("bddx",)))
        synth_s = time.perf_counter() - t
        b = raw / "bddx"
        ds = Path(d) / "ds"
        t0, c0 = time.perf_counter(), time.process_time()
        s = convert_bddx(Inputs(str(b / "BDD-X-Annotations_v1.csv"), str(b / "videos"), str(b / "info"), str(b)), ds)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        frames = s.manifest["counts"]["frames"]
        ep_bytes = sum(p.stat().st_size for p in (ds / "episodes").rglob("*") if p.is_file())
        cam_bytes = sum(p.stat().st_size for p in (ds / "episodes").rglob("camera.parquet"))
        video_bytes = sum(p.stat().st_size for p in (b / "videos").iterdir())
        out["convert"] = {
            "clips": args.clips, "episodes": s.manifest["counts"]["episodes"], "frames": frames,
            "video": "640x360 MPEG-4 at 15 frames/s, resampled to 10 Hz", "workers": 1,
            "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
            "frames_per_s_per_core": round(frames / cpu, 1), "frames_per_s_wall": round(frames / wall, 1),
            "bytes_per_frame": round(ep_bytes / frames), "camera_bytes_per_frame": round(cam_bytes / frames),
            "source_video_bytes_per_10hz_frame": round(video_bytes / frames),
            "synth_s_untimed": round(synth_s, 1)}
    return out
