"""Output folders that are never someone else's: one check shared by every writing command.

A command may write into ``out`` only when ``out`` is not one of its inputs, does not lie
inside one (nor an input inside it), and is either absent, empty, or a folder this kind of
command made (it holds one of the kind's marker files). ``--force`` lets a command write into
a foreign non-empty folder; it still never deletes a file it did not write.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from mdnex import paths
from mdnex.errors import MdnexError

MARKERS: dict[str, tuple[str, ...]] = {
    "dataset": (paths.MANIFEST, paths.LEDGER_DIR),
    "results": ("run.json", "summary.json"),
    "synth": (paths.SYNTH_MANIFEST,),
    "reproduce": (".stages",),
    "checkpoint": ("model.safetensors", "model.train.safetensors"),
}
"""Files (or folders) whose presence says a folder was made by a command of that kind."""


def _inside(a: Path, b: Path) -> bool:
    return a == b or b in a.parents


def check_output_folder(out: str | Path, kind: str, inputs: Iterable[str | Path] = (), force: bool = False) -> Path:
    """Refuse (one-line :class:`MdnexError`) an output folder that is an input, lies inside one or
    holds one, or is non-empty without a ``kind`` marker (unless ``force``). Returns the resolved path."""
    if kind not in MARKERS:
        raise ValueError(f"unknown output kind {kind!r}")
    o = Path(out).expanduser().resolve()
    for i in inputs:
        p = Path(i).expanduser().resolve()
        if _inside(o, p):
            raise MdnexError(out, f"the output folder is, or lies inside, the input {i}; choose another --out")
        if _inside(p, o):
            raise MdnexError(out, f"the output folder holds the input {i}; choose another --out")
    if o.exists() and not o.is_dir():
        raise MdnexError(out, "exists and is not a folder")
    if o.is_dir() and any(o.iterdir()) and not any((o / m).exists() for m in MARKERS[kind]) and not force:
        raise MdnexError(out, f"is not empty and was not made by mdnex (no {' or '.join(MARKERS[kind])}); "
                              "choose an empty or new folder, or pass --force to write into it")
    return o


MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_output_file(out: str | Path, inputs: Iterable[str | Path] = (), force: bool = False) -> Path:
    """Refuse an MCAP output file that lies inside an input, or exists and is not an MCAP file."""
    o = Path(out).expanduser().resolve()
    for i in inputs:
        if _inside(o, Path(i).expanduser().resolve()):
            raise MdnexError(out, f"lies inside the input {i}; write the MCAP file elsewhere")
    if o.is_dir():
        raise MdnexError(out, "is a folder; give a file name")
    if o.exists() and not force:
        with open(o, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise MdnexError(out, "exists and is not an MCAP file; choose another --out or pass --force")
    return o


__all__ = ["MARKERS", "check_output_folder", "check_output_file"]
