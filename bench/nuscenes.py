"""nuScenes converter: one 20 s scene end to end on one core, and peak RSS for 24 vs 96 scenes.

Data: a ``mdnex synth`` dataroot (``--dataroot D [--version v1.0-synth]``), else the minimal
junction dataroot written with 20 s scenes. Timings: the whole ``convert_nuscenes`` call for
one scene (table index, CAN, camera bytes, map, assembler, region raster, 200 BEV crops,
Parquet writes), plus a per-stage breakdown. Peak RSS: each conversion in a fresh process
(``VmHWM`` of that process). Target: <= 2 s per 20 s scene on one core; RSS flat in the scene count.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from mdnex.converters.assemble import assemble_episodes
from mdnex.converters.common import read_explanations
from mdnex.converters.nuscenes import convert_nuscenes, scene_names
from mdnex.converters.nuscenes.minimal import write_dataroot
from mdnex.converters.nuscenes.scene import scene_log
from mdnex.converters.nuscenes.tables import NuScenesIndex
from mdnex.io.writer import DatasetWriter

CHILD = r"""
import json, resource, sys, time
from mdnex.converters.nuscenes import convert_nuscenes
from mdnex.io.writer import DatasetWriter
from mdnex.converters.nuscenes import scene_names
root, version, out, n = sys.argv[1:5]
def peak():
    # VmHWM belongs to this process image; ru_maxrss would also count the parent's memory at fork
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t = time.perf_counter()
s = convert_nuscenes(root, version, out, scenes=scene_names(root, version)[:int(n)], finalize=False)
conv_s, conv_rss = time.perf_counter() - t, peak()
t = time.perf_counter()
DatasetWriter(out, "bench").finalize()
print(json.dumps({"seconds": conv_s, "converted": s.converted, "failed": len(s.failed),
                  "peak_rss_mb_converting": conv_rss, "finalize_s": time.perf_counter() - t,
                  "peak_rss_mb_with_finalize": peak()}))
"""


def _arg(argv, name, default=None):
    return argv[argv.index(name) + 1] if name in argv else default


def _rss(root: Path, version: str, out: Path, n: int) -> dict:
    r = subprocess.run([sys.executable, "-c", CHILD, str(root), version, str(out), str(n)], capture_output=True,
                       text=True, timeout=1800)
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=()) -> dict:
    cv2.setNumThreads(1)
    argv = list(argv)
    tmp = tempfile.TemporaryDirectory()
    base = Path(tmp.name)
    dataroot = _arg(argv, "--dataroot")
    version = _arg(argv, "--version", "v1.0-synth" if dataroot else "v1.0-mini")
    counts = [int(v) for v in _arg(argv, "--rss-scenes", "24,96").split(",")]
    if dataroot is None:
        t = time.perf_counter()
        one = write_dataroot(base / "one", version, n_scenes=1, duration_s=20.0)
        write_s = time.perf_counter() - t
    else:
        one, write_s = Path(dataroot), None
    first = scene_names(one, version)[0]

    # end to end, one scene, in process
    t = time.perf_counter()
    s = convert_nuscenes(one, version, base / "ds1", scenes=[first])
    e2e = time.perf_counter() - t
    # stage breakdown (same scene, warm imports)
    stages = {}
    t = time.perf_counter()
    index = NuScenesIndex(one, version, [first])
    stages["index_s"] = time.perf_counter() - t
    t = time.perf_counter()
    log = scene_log(index, first, {}, read_explanations(Path(one), levels=1))
    stages["scene_log_s"] = time.perf_counter() - t
    t = time.perf_counter()
    eps = assemble_episodes(log)
    stages["assemble_s"] = time.perf_counter() - t
    t = time.perf_counter()
    DatasetWriter(base / "ds2", "bench").write_item(first, eps)
    stages["write_s"] = time.perf_counter() - t
    n_frames = len(eps[0].tables["frames"])

    rss = {}
    for n in counts:
        if dataroot is None:
            root = write_dataroot(base / f"nus{n}", version, n_scenes=n, duration_s=20.0)
        else:
            root = Path(dataroot)
        names = scene_names(root, version)
        if len(names) < n:
            rss[str(n)] = {"error": f"the dataroot has only {len(names)} scenes"}
            continue
        rss[str(n)] = _rss(root, version, base / f"out{n}", n)
        if "seconds" in rss[str(n)]:
            rss[str(n)]["seconds_per_scene"] = rss[str(n)]["seconds"] / max(rss[str(n)]["converted"], 1)
    tmp.cleanup()
    return {
        "data": "synth dataroot" if dataroot else "minimal junction dataroot (20 s scenes)",
        "scene": first, "frames": n_frames, "converted": s.converted,
        "one_scene_end_to_end_s": round(e2e, 3), "target_s": 2.0,
        "stages_s": {k: round(v, 4) for k, v in stages.items()},
        "dataroot_write_s": None if write_s is None else round(write_s, 3),
        "peak_rss_by_scene_count": rss,
    }


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:]), indent=2))
