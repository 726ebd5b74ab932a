"""Packaging: pyproject.toml declares every package, and nothing imports the bare folder names.

``converters/``, ``metrics/`` and ``leaderboard/`` install as ``mdnex.converters``,
``mdnex.metrics`` and ``mdnex.leaderboard``; a bare ``import metrics`` from the repository root
would load a second copy of each module, with its own registries and caches.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MAPPED = ("converters", "metrics", "leaderboard")
SOURCE_DIRS = ("mdnex", *MAPPED, "bench", "tests")


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _folder_packages() -> set[str]:
    found = set()
    for name, folder in _setuptools()["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    return found


def test_package_dir_maps_each_top_level_folder_into_mdnex():
    assert _setuptools()["package-dir"] == {"mdnex": "mdnex", **{f"mdnex.{f}": f for f in MAPPED}}


def test_declared_packages_are_exactly_the_folders_with_an_init():
    assert set(_setuptools()["packages"]) == _folder_packages()


def _bare_imports(path: Path) -> list[str]:
    hits = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        hits += [f"{path.relative_to(ROOT)}:{node.lineno} imports {n}" for n in names
                 if n.split(".")[0] in MAPPED]
    return hits


def test_no_module_imports_a_bare_folder_name():
    hits = [h for d in SOURCE_DIRS for p in sorted((ROOT / d).rglob("*.py")) for h in _bare_imports(p)]
    assert not hits, "\n".join(hits)


@pytest.mark.parametrize("folder", MAPPED)
def test_a_bare_import_from_the_repository_root_fails_with_one_line(folder):
    proc = subprocess.run([sys.executable, "-c", f"import {folder}"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode != 0
    assert f"as mdnex.{folder}" in proc.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("folder", MAPPED)
def test_each_mapped_package_says_its_import_name(folder):
    import importlib

    module = importlib.import_module(f"mdnex.{folder}")
    assert f"mdnex.{folder}" in module.__doc__


def _package_of(path: Path) -> Path:
    """The nearest folder above ``path`` that is a package (holds ``__init__.py``)."""
    folder = path.parent
    while not (folder / "__init__.py").is_file():
        folder = folder.parent
    return folder


def test_package_data_patterns_ship_every_data_file():
    """Every tracked non-Python file in a package folder (templates, checkpoints, rules, reported
    tables) reaches the wheel: setuptools matches ``package-data`` patterns from the package folder."""
    tracked = subprocess.run(["git", "ls-files", *_setuptools()["package-dir"].values()], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
    data = [ROOT / f for f in tracked if not f.endswith(".py")]
    assert any("templates" in p.parts for p in data) and any("checkpoints" in p.parts for p in data)
    patterns = _setuptools()["package-data"]["*"]
    for p in data:
        package = _package_of(p)
        assert any(p in package.glob(pat) for pat in patterns), f"{p.relative_to(ROOT)} matches no package-data pattern"
