"""Full-scale runs, measured as a user runs them (docs/scale.md). Prints JSON.

``python -m bench scale nuscenes --dataroot D [--version v1.0-synth] [--workers W] [--out DS]``
    converts a whole dataroot (e.g. ``mdnex synth --scale trainval``) with ``mdnex convert nuscenes``
    in a child process and reports wall seconds, CPU seconds, seconds per scene and the peak RSS,
    sampled every 0.2 s from /proc: of the largest process and of the whole process tree (workers
    included). Table row counts come from the dataroot's ``synth.json`` when it has one.

``python -m bench scale waymo --input DIR --address HOST:PORT [--models a,b] [--workers W] [--out DIR]``
    converts WOMD Scenario files and evaluates each model closed loop (``--split all``), once with
    ``--executor local`` and once with ``--executor ray --address``; reports per-item costs and
    whether the two datasets' fingerprints and every per-episode result are identical. The Ray
    cluster is the caller's (``ray start --head`` plus more nodes); the bench does not start one.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _arg(argv, name, default=None):
    return argv[argv.index(name) + 1] if name in argv else default


def _tree(pid: int) -> list[int]:
    """pid and its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(p))
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        out.append(q)
        todo += children.get(q, [])
    return out


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def measure(cmd: list[str], period_s: float = 0.2) -> dict:
    """Run cmd; wall and CPU seconds, peak RSS of its largest process and of its whole tree [MB]."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak_one = peak_tree = 0.0
    while p.poll() is None:
        rss = [_rss_mb(q) for q in _tree(p.pid)]
        peak_one, peak_tree = max(peak_one, max(rss, default=0.0)), max(peak_tree, sum(rss))
        time.sleep(period_s)
    out, err = p.communicate()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"command": " ".join(cmd), "returncode": p.returncode, "wall_s": round(wall, 2),
            "cpu_s": round(cpu, 2), "peak_rss_mb_process": round(peak_one, 1),
            "peak_rss_mb_tree": round(peak_tree, 1), "stdout_tail": out[-400:], "stderr_tail": err[-400:]}


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def _mdnex() -> list[str]:
    beside = Path(sys.executable).with_name("mdnex")   # the venv's entry point, else the one on PATH
    return [str(beside) if beside.exists() else (shutil.which("mdnex") or "mdnex")]


def bench_nuscenes(argv) -> dict:
    root = Path(_arg(argv, "--dataroot"))
    version = _arg(argv, "--version", "v1.0-synth")
    workers = int(_arg(argv, "--workers", 1))
    out = Path(_arg(argv, "--out") or tempfile.mkdtemp(prefix="mdnex-scale-"))
    manifest = root.parent / "synth.json"
    rows = json.loads(manifest.read_text()).get("nuscenes", {}).get("rows") if manifest.exists() else None
    load0 = _load()
    run = measure(_mdnex() + ["convert", "nuscenes", "--dataroot", str(root), "--version", version, "--out", str(out),
                              "--workers", str(workers), "-q"])
    n = len(json.loads((root / version / "scene.json").read_text()))
    res = {"dataroot": str(root), "version": version, "workers": workers, "scenes": n, "table_rows": rows,
           "convert": run, "seconds_per_scene": round(run["wall_s"] / n, 3),
           "cpu_seconds_per_scene": round(run["cpu_s"] / n, 3), "load_before": load0, "load_after": _load(),
           "budget": {"peak_rss_mb": 1536, "wall_s": 900}}
    res["within_budget"] = run["returncode"] == 0 and run["peak_rss_mb_tree"] <= 1536 and run["wall_s"] <= 900
    if "--keep" not in argv and _arg(argv, "--out") is None:
        shutil.rmtree(out, ignore_errors=True)
    return res


def _results(folder: Path):
    import pandas as pd

    d = pd.read_parquet(folder / "episodes.parquet").sort_values("episode_id").reset_index(drop=True)
    per_ep = {p.stem: json.loads(p.read_text()).get("outcome") for p in sorted((folder / "episodes").glob("*.json"))}
    return d, per_ep


def bench_waymo(argv) -> dict:
    import pandas as pd

    src = _arg(argv, "--input")
    address = _arg(argv, "--address")
    models = (_arg(argv, "--models") or "constant-velocity,pure-pursuit").split(",")
    workers = _arg(argv, "--workers", "2")
    base = Path(_arg(argv, "--out") or tempfile.mkdtemp(prefix="mdnex-scale-"))
    res: dict = {"input": src, "address": address, "models": models, "workers": int(workers), "load_before": _load()}
    runs = {"local": ["--executor", "local"], "ray": ["--executor", "ray", "--address", address, "--workers", workers]}
    for ex, flags in runs.items():
        ds = base / ex / "dataset"
        r = measure(_mdnex() + ["convert", "waymo", "--input", src, "--out", str(ds), "-q"] + flags)
        n = len(pd.read_parquet(ds / "episodes.parquet")) if r["returncode"] == 0 else 0
        res[f"convert_{ex}"] = dict(r, episodes=n, seconds_per_item=round(r["wall_s"] / max(n, 1), 3),
                                    cpu_seconds_per_item=round(r["cpu_s"] / max(n, 1), 3))
        for m in models:
            r = measure(_mdnex() + ["evaluate", str(ds), "--model", m, "--split", "all", "--out",
                                    str(base / ex / "eval" / m), "-q"] + flags)
            res[f"evaluate_{ex}_{m}"] = dict(r, seconds_per_episode=round(r["wall_s"] / max(n, 1), 3),
                                             cpu_seconds_per_episode=round(r["cpu_s"] / max(n, 1), 3))
    fp = {ex: json.loads((base / ex / "dataset" / "mdnex.json").read_text())["fingerprint"] for ex in runs}
    res["dataset_fingerprints"] = fp
    res["dataset_fingerprints_identical"] = fp["local"] == fp["ray"]
    for m in models:
        (a, ja), (b, jb) = _results(base / "local" / "eval" / m), _results(base / "ray" / "eval" / m)
        res[f"results_identical_{m}"] = bool(a.equals(b) and ja == jb)
    res["load_after"] = _load()
    res["note"] = "Ray figures are wall seconds of the driver; the CPU seconds of Ray workers are not counted"
    if "--keep" not in argv and _arg(argv, "--out") is None:
        shutil.rmtree(base, ignore_errors=True)
    return res


def main(argv=()) -> dict:
    argv = list(argv)
    if not argv or argv[0] not in ("nuscenes", "waymo"):
        print("usage: python -m bench scale nuscenes --dataroot D [...] | waymo --input DIR --address A [...]",
              file=sys.stderr)
        return {"figure": None}
    return bench_nuscenes(argv[1:]) if argv[0] == "nuscenes" else bench_waymo(argv[1:])
