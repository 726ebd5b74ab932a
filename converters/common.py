"""What every converter shares: track resampling, explanations, render references, lineage and the run.

The ego frames table of a global pose track (expert labels by the inverse rollout model) is
:func:`mdnex.sim.labels.build_ego_frames`, so every source labels episodes the same way.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.geometry.se2 import wrap_angle
from mdnex.parallel import run_items
from mdnex.paths import SCENARIO_TAGS_FILE, SYNTH_MANIFEST
from mdnex.subset.card import write_data_card


def resample_track(t_src_us: np.ndarray, t_dst_us: np.ndarray, x, y, z, yaw):
    """Linear position / shortest-arc yaw interpolation of a track onto new times.

    Returns (x, y, z, yaw, inside) with ``inside`` false where t_dst is outside the source span.
    """
    t_src = np.asarray(t_src_us, dtype=np.float64)
    t_dst = np.asarray(t_dst_us, dtype=np.float64)
    uy = np.unwrap(np.asarray(yaw, dtype=np.float64))
    out = [np.interp(t_dst, t_src, np.asarray(v, dtype=np.float64)) for v in (x, y, z, uy)]
    inside = (t_dst >= t_src[0]) & (t_dst <= t_src[-1])
    return out[0], out[1], out[2], wrap_angle(out[3]), inside


EXPLANATIONS_FILE = "explanations.jsonl"
EXPLANATION_COLUMNS = ["source_id", "start_us", "end_us", "maneuver", "action", "justification"]


def _read_jsonl(folder: Path, name: str, levels: int, row, columns: list[str], what: str) -> pd.DataFrame | None:
    """``name`` in ``folder`` or up to ``levels`` parents above it, one ``row(dict)`` per line."""
    folder = Path(folder)
    for p in [folder, *folder.parents][: levels + 1]:
        path = p / name
        if not path.exists():
            continue
        rows = []
        with open(path, encoding="utf-8") as f:
            for k, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rows.append(row(json.loads(line)))
                except (ValueError, KeyError, TypeError) as e:
                    raise MdnexError(f"{path}:{k}", f"bad {what} record ({type(e).__name__}: {e})") from None
        return pd.DataFrame(rows, columns=columns)
    return None


def read_explanations(folder: Path, levels: int = 2) -> pd.DataFrame | None:
    """BDD-X-style ``explanations.jsonl`` in ``folder`` or up to ``levels`` parents above it.

    One JSON object per line: source_id (scene name / scenario or segment id), start_us,
    end_us, maneuver, action, justification. Returns None when there is no such file.
    """
    return _read_jsonl(folder, EXPLANATIONS_FILE, levels, lambda r: {
        "source_id": str(r["source_id"]), "start_us": int(r["start_us"]), "end_us": int(r["end_us"]),
        "maneuver": str(r.get("maneuver", "")), "action": str(r.get("action", "")),
        "justification": str(r.get("justification", ""))}, EXPLANATION_COLUMNS, "explanation")


SCENARIO_TAG_COLUMNS = ["source_id", "start_us", "end_us", "type"]


def _scenario_row(r: dict) -> dict:
    kind = str(r["type"])
    if kind not in C.SCENARIO_TYPES + (C.SCENARIO_NOMINAL,):
        raise ValueError(f"unknown scenario type {kind!r}")
    return {"source_id": str(r["source_id"]), "start_us": int(r["start_us"]), "end_us": int(r["end_us"]),
            "type": kind}


def read_scenario_tags(folder: Path, levels: int = 2) -> pd.DataFrame | None:
    """``scenario_tags.jsonl`` (:data:`mdnex.paths.SCENARIO_TAGS_FILE`) in ``folder`` or up to
    ``levels`` parents above it: source_id, start_us, end_us, type (constants.SCENARIO_TYPES or
    nominal). None when there is no such file (real dataroots): episodes are then ``unlabelled``."""
    return _read_jsonl(folder, SCENARIO_TAGS_FILE, levels, _scenario_row, SCENARIO_TAG_COLUMNS, "scenario tag")


def explanations_for(table: pd.DataFrame | None, source_id: str) -> pd.DataFrame | None:
    """The rows of one scene / segment, without the ``source_id`` column (None when there are none);
    for explanations and scenario tags alike."""
    if table is None or not len(table):
        return None
    rows = table[table["source_id"] == source_id].drop(columns="source_id").reset_index(drop=True)
    return rows if len(rows) else None


def portable_source_paths(paths: tuple[str, ...], keep: int = 2) -> tuple[str, ...]:
    """Source files as their last ``keep`` path components (e.g. ``scenario/training.tfrecord-00001``).

    Episodes must not record where the raw data happened to sit on disk: the fingerprint covers
    the episode row, and the same inputs must give the same fingerprint wherever they live.
    """
    return tuple("/".join(Path(p).parts[-keep:]) for p in paths)


def is_synthetic(path: str | Path, levels: int = 3) -> bool:
    """True when a ``mdnex synth`` marker sits in the file's folder or up to ``levels`` above it."""
    folder = Path(path).resolve().parent
    return any((p / SYNTH_MANIFEST).exists() for p in [folder, *folder.parents][: levels + 1])


RENDER_KEY = "render"
"""``synth.json`` block of per-scene render references, and the lineage key an episode copies its own into."""


def read_render_references(folder: str | Path, levels: int = 3) -> dict[str, dict] | None:
    """The render references of ``mdnex synth`` scenes, {source id: reference}, from the ``synth.json`` in
    ``folder`` or up to ``levels`` parents above it; None without one (or an unreadable one, or one
    written before render references existed)."""
    folder = Path(folder).resolve()
    for p in [folder, *folder.parents][: levels + 1]:
        path = p / SYNTH_MANIFEST
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        refs = data.get(RENDER_KEY) if isinstance(data, dict) else None
        if not isinstance(refs, dict):
            return None
        return {str(k): v for k, v in refs.items() if isinstance(v, dict)}
    return None


def add_render_reference(lineage: dict, refs: dict[str, dict] | None, source_id: str) -> dict:
    """``lineage`` with the scene's render reference under ``"render"`` when ``refs`` has one (in place)."""
    ref = (refs or {}).get(str(source_id))
    if ref is not None:
        lineage[RENDER_KEY] = dict(ref)
    return lineage


def run_and_record(writer, fn, todo: list, item_id=lambda item: item, **run_kwargs) -> tuple[int, int, dict]:
    """Run ``fn`` over the work items with ``mdnex.parallel.run_items`` and fill the writer's ledger.

    ``fn(item)`` writes its episodes and returns their ids; a failure becomes a one-line ledger
    entry naming the item. Returns (items converted, episodes written, {item id: message}).
    """
    converted = episodes = 0
    failed: dict[str, str] = {}
    for item, result in run_items(fn, todo, **run_kwargs):
        key = item_id(item)
        if isinstance(result, BaseException):
            msg = str(result) if isinstance(result, MdnexError) else f"{key}: {type(result).__name__}: {result}"
            failed[key] = " ".join(msg.split())
            writer.record_failure(key, failed[key])
        else:
            converted += 1
            episodes += len(result)
    return converted, episodes, failed


def finalize_dataset(writer, extra: dict | None = None) -> dict:
    """``writer.finalize`` and then the dataset's data card: every converted dataset gets one. Returns the manifest."""
    manifest = writer.finalize(extra=extra)
    write_data_card(writer.root)
    return manifest
