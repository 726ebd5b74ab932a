"""The dataset manifest ``mdnex.json`` and the ``episodes`` table.

Manifest keys: ``format_version`` (semver), ``package_version``, ``created_by`` (the
command), ``counts`` {episodes, frames, agents, failed_items}, ``splits`` and ``sources``
{name: episodes}, ``locations``, ``map_layers`` {layer: elements}, ``modalities``
{has_camera, has_can, has_traffic_lights, has_explanations: episodes}, ``fingerprint``
(sha256 over the sorted episode fingerprints) and, for linked subsets, ``links``
{episode_id: source dataset root}.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from mdnex import __version__, paths
from mdnex import constants as C
from mdnex.errors import FormatVersionError, MdnexError
from mdnex.format import schema as S
from mdnex.io.atomic import write_bytes_atomic
from mdnex.io.fingerprint import dataset_fingerprint

MODALITIES = ("has_camera", "has_can", "has_traffic_lights", "has_explanations")


def _major(version: str) -> int:
    try:
        return int(str(version).split(".")[0])
    except ValueError:
        return -1


def check_format_version(found: str, where: object) -> None:
    """Refuse a dataset whose major format version differs from this package's."""
    if _major(found) != _major(C.FORMAT_VERSION):
        raise FormatVersionError(where, f"format version {found} is not readable by mdnex {__version__} "
                                        f"(format version {C.FORMAT_VERSION}); "
                                        + ("upgrade mdnex" if _major(found) > _major(C.FORMAT_VERSION)
                                           else "re-convert the dataset"))


def write_episodes_table(root: Path, rows: list[dict]) -> None:
    table = pa.Table.from_pylist(rows, schema=S.EPISODES) if rows else S.EPISODES.empty_table()
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    write_bytes_atomic(Path(root) / paths.EPISODES_TABLE, sink.getvalue().to_pybytes())


def build_manifest(metas: list[dict], command: str, links: dict | None = None, failed: int = 0,
                   extra: dict | None = None) -> dict:
    rows = [m["row"] for m in metas]
    layers: Counter = Counter()
    for m in metas:
        layers.update(m.get("stats", {}).get("map_layers", {}))
    manifest = {
        "format_version": C.FORMAT_VERSION,
        "package_version": __version__,
        "created_by": command,
        "counts": {
            "episodes": len(rows),
            "frames": int(sum(r["n_frames"] for r in rows)),
            "agents": int(sum(m.get("stats", {}).get("n_agent_tracks", 0) for m in metas)),
            "failed_items": failed,
        },
        "splits": dict(sorted(Counter(r["split"] for r in rows).items())),
        "sources": dict(sorted(Counter(r["source"] for r in rows).items())),
        "locations": dict(sorted(Counter(r["location"] for r in rows).items())),
        "map_layers": dict(sorted(layers.items())),
        "modalities": {k: int(sum(bool(r[k]) for r in rows)) for k in MODALITIES},
        "fingerprint": dataset_fingerprint({r["episode_id"]: r["fingerprint"] for r in rows}),
    }
    if links:
        manifest["links"] = dict(sorted(links.items()))
    if extra:
        manifest.update(extra)
    return manifest


def read_manifest(root: Path) -> dict:
    p = Path(root) / paths.MANIFEST
    if not p.exists():
        raise MdnexError(p, "missing manifest; not an mdnex dataset (or its conversion never finished)")
    try:
        manifest = json.loads(p.read_text())
    except ValueError as e:
        raise MdnexError(p, f"broken JSON ({e})") from None
    check_format_version(manifest.get("format_version", "0"), p)
    return manifest
