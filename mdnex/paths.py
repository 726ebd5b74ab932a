"""Path templates of an MD-NEX dataset folder. Every on-disk name is defined here.

Layout::

    DS/
      mdnex.json                      manifest (format version, counts, fingerprint)
      episodes.parquet                one row per episode (see docs/format.md)
      README.md                       data card
      ledger/<item_id>.json           per work item: done (episode ids) or failed (error)
      episodes/<episode_id>/
        meta.json                     the episode row, as written
        frames.parquet  agents.parquet  map.parquet  signals.parquet
        route.parquet   explanations.parquet
        camera.parquet                JPEG bytes per frame, as in the source
        bev.parquet                   packed BEV crop per frame
        region.npz                    region raster (episode footprint + margin)
"""

from __future__ import annotations

import re
from pathlib import Path

MANIFEST = "mdnex.json"
EPISODES_TABLE = "episodes.parquet"
DATA_CARD = "README.md"
LEDGER_DIR = "ledger"
EPISODES_DIR = "episodes"
EPISODE_META = "meta.json"
REGION_RASTER = "region.npz"
TMP_PREFIX = ".tmp-"
SYNTH_MANIFEST = "synth.json"
"""Written by ``mdnex synth`` at the root of its output (seed, counts, render references)."""
SCENARIO_TAGS_FILE = "scenario_tags.jsonl"
"""Beside a raw dataroot (as ``explanations.jsonl``): scenario-type tags with time spans, one JSON
object per line (source_id, start_us, end_us, type); ``mdnex synth`` writes it."""

EPISODE_TABLES = ("frames", "agents", "map", "signals", "route", "explanations", "camera", "bev")
"""Per-episode Parquet tables, each stored as ``<name>.parquet``."""

_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,199}$")


def check_id(item_id: str) -> str:
    """Return ``item_id`` if it is safe as a folder name, else raise ValueError."""
    if not _SAFE_ID.match(item_id) or ".." in item_id:
        raise ValueError(f"unsafe id for a file name: {item_id!r}")
    return item_id


def episode_dir(root: Path, episode_id: str) -> Path:
    return Path(root) / EPISODES_DIR / check_id(episode_id)


def table_path(root: Path, episode_id: str, table: str) -> Path:
    if table not in EPISODE_TABLES:
        raise ValueError(f"unknown episode table {table!r}")
    return episode_dir(root, episode_id) / f"{table}.parquet"


def ledger_path(root: Path, item_id: str) -> Path:
    return Path(root) / LEDGER_DIR / f"{check_id(item_id)}.json"
