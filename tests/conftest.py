"""Shared fixtures: real-data folder, the separate nuscenes-devkit venv, small generated episodes."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
"""Under ``CI=true`` a test whose oracle (real data, devkit venv, Chromium, Ray) is missing fails."""


def oracle_missing(reason: str):
    """Skip locally; fail under CI, where every oracle must be installed (``.ci/run``)."""
    if CI:
        pytest.fail(f"oracle missing under CI=true: {reason}", pytrace=False)
    pytest.skip(reason)


def _realdata_dir() -> Path:
    env = os.environ.get("MDNEX_REALDATA")
    return Path(env) if env else REPO.parent / "shared" / "realdata"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """The folder of real nuScenes/Waymo files (``MDNEX_REALDATA``); skips when absent."""
    d = _realdata_dir()
    if not d.is_dir():
        oracle_missing("real data folder not found (set MDNEX_REALDATA)")
    return d


@pytest.fixture(scope="session")
def devkit_python() -> Path:
    """Python of the separate nuscenes-devkit venv (``MDNEX_DEVKIT_PYTHON``); skips when absent."""
    env = os.environ.get("MDNEX_DEVKIT_PYTHON")
    exe = Path(env) if env else REPO / ".venv-devkit" / "bin" / "python"
    if not exe.exists():
        oracle_missing("nuscenes-devkit venv not found (set MDNEX_DEVKIT_PYTHON)")
    ok = subprocess.run([str(exe), "-c", "import nuscenes"], capture_output=True)
    if ok.returncode != 0:
        oracle_missing("nuscenes-devkit is not importable in its venv")
    return exe


@pytest.fixture
def tiny_dataset(tmp_path):
    """A finalized two-episode dataset written with the real writer (see episode_factory)."""
    from episode_factory import write_dataset

    return write_dataset(tmp_path / "ds", n_episodes=2)


@pytest.fixture(scope="session")
def chromium() -> str:
    """Path of a headless-capable Chromium (Debian ``chromium``); skips locally, fails under CI."""
    import shutil

    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        oracle_missing("chromium is not installed")
    return exe


@pytest.fixture(scope="session")
def ray_module():
    """The ``ray`` package (the ``ray`` extra); skips locally, fails under CI."""
    import importlib

    try:
        return importlib.import_module("ray")
    except ImportError:
        oracle_missing("the ray extra is not installed")
