"""The layer order of mdnex: a module may import only from its own layer or lower ones.

Every module under ``mdnex/``, ``converters/``, ``metrics/`` and ``leaderboard/`` is parsed
with ``ast``; every import counts (module level, inside functions, under ``TYPE_CHECKING``,
relative ``from . import``). ``LAYERS`` is the one table of the order; docs/architecture.md
explains it.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FOLDERS = {"mdnex": "mdnex", "converters": "mdnex.converters", "metrics": "mdnex.metrics",
           "leaderboard": "mdnex.leaderboard"}
"""Source folder -> the package name it installs as."""

LAYERS = (
    ("foundation", ("mdnex", "mdnex.constants", "mdnex.errors", "mdnex.paths", "mdnex.geometry", "mdnex.format",
                    "mdnex.lifetime", "mdnex.parallel", "mdnex.simd")),
    ("io", ("mdnex.io",)),
    ("raster", ("mdnex.raster",)),
    ("sim", ("mdnex.sim",)),
    ("metrics", ("mdnex.metrics",)),
    ("subset", ("mdnex.subset",)),
    ("converters", ("mdnex.converters",)),
    ("synth", ("mdnex.synth",)),
    ("api", ("mdnex.api", "mdnex.plugin", "mdnex.sim.contract")),
    ("eval", ("mdnex.eval",)),
    ("models", ("mdnex.models",)),
    ("train", ("mdnex.train",)),
    ("leaderboard", ("mdnex.leaderboard",)),
    ("cli", ("mdnex.cli",)),
)
"""Lowest first. A module belongs to the layer of its longest listed prefix. ``mdnex`` as an import
target is the package root's ``__version__`` (foundation; the rest of the root is lazy re-exports of
the public API), while the root module's own imports are checked as the top layer (it is the facade)."""

RANK = {prefix: k for k, (_, prefixes) in enumerate(LAYERS) for prefix in prefixes}
NAME = [name for name, _ in LAYERS]
TOP = len(LAYERS) - 1


def layer_of(module: str) -> int:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in RANK:
            return RANK[prefix]
    raise KeyError(module)


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package ``__init__``)."""
    out = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("").parts
            is_pkg = rel[-1] == "__init__"
            parts = rel[:-1] if is_pkg else rel
            out[".".join((package, *parts))] = (path, is_pkg)
    return out


def _targets(node: ast.AST, module: str, is_pkg: bool, known) -> list[str]:
    """The mdnex modules an import statement loads (``from pkg import sub`` names the submodule)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        base = module.split(".") if is_pkg else module.split(".")[:-1]
        base = ".".join(base[: len(base) - node.level + 1])
        source = f"{base}.{node.module}" if node.module else base
    else:
        source = node.module
    return [f"{source}.{a.name}" if f"{source}.{a.name}" in known else source for a in node.names]


def _upward(module: str, is_pkg: bool, source: str, where: str, known) -> list[str]:
    """'where:line: ...' for each import of ``source`` (the text of ``module``) from a higher layer."""
    own = TOP if module == "mdnex" else layer_of(module)
    out = []
    for node in ast.walk(ast.parse(source, where)):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        for target in sorted(set(_targets(node, module, is_pkg, known))):
            if target != "mdnex" and not target.startswith("mdnex."):
                continue
            theirs = RANK["mdnex"] if target == "mdnex" else layer_of(target)
            if theirs > own:
                out.append(f"{where}:{node.lineno}: {module} ({NAME[own]}) imports {target} ({NAME[theirs]})")
    return out


def violations() -> list[str]:
    known = _modules()
    return [v for module, (path, is_pkg) in sorted(known.items())
            for v in _upward(module, is_pkg, path.read_text(), str(path.relative_to(ROOT)), known)]


def test_every_module_has_a_layer():
    for module in _modules():
        layer_of(module)


def test_no_module_imports_from_a_higher_layer():
    found = violations()
    assert not found, "imports from a higher layer:\n" + "\n".join(found)


def test_the_check_sees_every_kind_of_import():
    known = _modules()
    source = ("from mdnex.metrics.rules import load_rules\n"
              "def f():\n"
              "    from ..metrics import checker\n"
              "    import mdnex.eval.runner\n"
              "    from mdnex import constants, __version__\n")
    found = _upward("mdnex.sim.x", False, source, "x.py", known)
    assert [v.split(": ", 1)[0] for v in found] == ["x.py:1", "x.py:3", "x.py:4"], found
    assert "imports mdnex.metrics.checker (metrics)" in found[1]
