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
