"""``mdnex validate``: every reference resolves and decodes, fingerprints match, schemas match."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mdnex import paths
from mdnex.errors import MdnexError
from mdnex.format import schema as S
from mdnex.format.bev import decode_bev
from mdnex.io.fingerprint import dataset_fingerprint, episode_fingerprint
from mdnex.io.reader import Dataset, read_table


def _check_episode(ds: Dataset, row: dict) -> list[str]:
    eid = row["episode_id"]
    root = ds.episode_root(eid)
    edir = paths.episode_dir(root, eid)
    problems = []
    if not edir.is_dir():
        return [f"{edir}: episode {eid} folder missing"]
    tables = {}
    for name in paths.EPISODE_TABLES:
        try:
            tables[name] = read_table(paths.table_path(root, eid, name), S.EPISODE_SCHEMAS[name])
        except MdnexError as e:
            problems.append(str(e))
    if problems:
        return problems
    n = row["n_frames"]
    fi = tables["frames"].column("frame_index").to_numpy()
    if len(fi) != n or not np.array_equal(fi, np.arange(n)):
        problems.append(f"{paths.table_path(root, eid, 'frames')}: frame_index is not 0..{n - 1}")
    for name in ("camera", "bev", "agents", "signals"):
        idx = tables[name].column("frame_index").to_numpy()
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            problems.append(f"{paths.table_path(root, eid, name)}: frame_index outside 0..{n - 1}")
    for i, blob in enumerate(tables["camera"].column("jpeg").to_pylist()):
        if blob is None or cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_REDUCED_COLOR_8) is None:
            problems.append(f"{paths.table_path(root, eid, 'camera')}: JPEG of row {i} does not decode")
            break
    for i, blob in enumerate(tables["bev"].column("bev").to_pylist()):
        try:
            decode_bev(blob)
        except (ValueError, TypeError) as e:
            problems.append(f"{paths.table_path(root, eid, 'bev')}: row {i}: {e}")
            break
    return problems + _content_problems(edir, row, tables, compare=not problems)


def _content_problems(edir: Path, row: dict, tables: dict, compare: bool = True) -> list[str]:
    """Unreadable region raster or meta, and (``compare``) a content that no longer hashes to the
    fingerprint its row states; one line each."""
    problems, region, meta = [], None, None
    rp = edir / paths.REGION_RASTER
    if rp.exists():
        try:
            with np.load(rp, allow_pickle=False) as z:
                region = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            problems.append(f"{rp}: unreadable region raster ({e})")
    try:
        meta = json.loads((edir / paths.EPISODE_META).read_text())["row"]
    except (OSError, ValueError, KeyError):
        problems.append(f"{edir / paths.EPISODE_META}: missing or broken")
    if compare and not problems:
        got = episode_fingerprint(meta, tables, region)
        if got != row["fingerprint"] or got != meta["fingerprint"]:
            problems.append(f"{edir}: fingerprint mismatch (stored {row['fingerprint'][:12]}, content {got[:12]})")
    return problems


def verify_episode(ds: Dataset, row: dict) -> None:
    """Integrity at use: raise a one-line MdnexError when an episode's tables, region raster or meta
    no longer hash to the fingerprint of its episodes row (a bit flip, a tampered table)."""
    eid = row["episode_id"]
    root = ds.episode_root(eid)
    tables = {name: read_table(paths.table_path(root, eid, name), S.EPISODE_SCHEMAS[name])
              for name in paths.EPISODE_TABLES}
    problems = _content_problems(paths.episode_dir(root, eid), row, tables)
    if problems:
        raise MdnexError(f"episode {eid}", problems[0] + "; it is not scored")


def validate_dataset(path: str | Path, progress: bool = False) -> list[str]:
    """All problems found, one line each (empty when the dataset is clean)."""
    try:
        ds = Dataset(path)
        episodes = ds.episodes
    except MdnexError as e:
        return [str(e)]
    problems = []
    rows = episodes.to_dict("records")
    manifest_path = Path(path) / paths.MANIFEST
    if not rows:
        problems.append(f"{Path(path) / paths.EPISODES_TABLE}: the dataset has no episodes")
    failed = int(ds.manifest.get("counts", {}).get("failed_items") or 0)
    if failed:
        problems.append(f"{manifest_path}: {failed} conversion item(s) failed (see {paths.LEDGER_DIR}/; "
                        "a rerun of the converter retries them)")
    for row in tqdm(rows, desc="validate", disable=not progress, leave=False):
        problems += _check_episode(ds, row)
    fp = dataset_fingerprint({r["episode_id"]: r["fingerprint"] for r in rows})
    if fp != ds.fingerprint:
        problems.append(f"{manifest_path}: dataset fingerprint mismatch with the episodes table")
    if ds.manifest.get("counts", {}).get("episodes") != len(rows):
        problems.append(f"{manifest_path}: episode count differs from the episodes table")
    return problems
