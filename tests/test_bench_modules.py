"""Every benchmark module imports and has a ``main`` (a refactor must not break ``python -m bench NAME``)."""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
NAMES = sorted(m.name for m in pkgutil.iter_modules([str(BENCH)]) if not m.name.startswith("_"))


def test_benchmarks_are_found():
    assert {"raster", "nuscenes", "store", "metrics"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_benchmark_imports(name):
    mod = importlib.import_module(f"bench.{name}")
    assert callable(getattr(mod, "main", None))


def test_paper_model_bench_needs_a_gpu_and_says_so():
    import subprocess
    import sys

    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: the paper bench would run for real")
    r = subprocess.run([sys.executable, "-m", "bench", "model", "--config", "paper"], cwd=BENCH.parent,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert '"figure": null' in r.stdout and "needs a CUDA GPU" in r.stderr


def test_forward_latency_path_runs_on_the_tiny_config():
    import torch

    from bench.model import forward_latency

    lat = forward_latency("tiny", "cpu", torch.float32, batches=(2,))
    assert set(lat) == {"batch_2"} and lat["batch_2"] > 0
