"""Merge datasets, select episodes, optionally re-split, and write the result.

Two output modes:

* ``link``: the new dataset holds ``episodes.parquet``, ``mdnex.json`` (with ``links``
  {episode_id: source dataset root, relative when possible}) and its data card; no
  episode is copied.
* ``copy``: episode folders are materialised by hard links (copies across file systems).

Episode folders are never rewritten: an episode keeps its content fingerprint, and a new
split assignment lives in the output's ``episodes`` table (which readers use). The whole
output is built in a temporary sibling folder and renamed into place.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mdnex import __version__, paths
from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.io.atomic import fresh_tmp_dir, replace_dir, write_json_atomic
from mdnex.io.manifest import build_manifest, read_manifest, write_episodes_table
from mdnex.io.reader import Dataset
from mdnex.subset.card import write_data_card
from mdnex.subset.select import Selection, excluded_by_tag, select
from mdnex.subset.split import SplitSpec, assign_splits

MODES = ("link", "copy")


@dataclass(frozen=True)
class Source:
    """One input dataset: its root, raw manifest and visible episodes (with resolved roots)."""

    root: Path
    manifest: dict
    episodes: pd.DataFrame   # the episodes table plus ``_root`` (where the episode folder lives)


def _raw_manifest(root: Path) -> dict:
    p = root / paths.MANIFEST
    if not p.exists():
        raise MdnexError(p, "missing manifest; not an mdnex dataset (or its conversion never finished)")
    try:
        return json.loads(p.read_text())
    except ValueError as e:
        raise MdnexError(p, f"broken JSON ({e})") from None


def _major(v: str) -> str:
    return str(v).split(".")[0]


def load_sources(roots: list[str | os.PathLike]) -> list[Source]:
    """Open every input; refuse inputs of different major format versions, naming both."""
    if not roots:
        raise MdnexError("--from", "no input dataset given")
    raws = [(Path(r), _raw_manifest(Path(r))) for r in roots]
    first_root, first = raws[0]
    fv0 = first.get("format_version", "0")
    for root, m in raws[1:]:
        fv = m.get("format_version", "0")
        if _major(fv) != _major(fv0):
            raise MdnexError(root, f"format version {fv} cannot be merged with {first_root} "
                                   f"(format version {fv0}): major versions differ")
    out = []
    for root, _ in raws:
        ds = Dataset(root)
        df = ds.episodes.copy()
        own = str(ds.root.resolve())
        links = ds.links
        df["_root"] = [str(ds.episode_root(e).resolve()) if e in links else own
                       for e in df["episode_id"].tolist()]
        out.append(Source(ds.root, ds.manifest, df))
    return out


def merge_sources(sources: list[Source]) -> tuple[pd.DataFrame, dict]:
    """One episodes table; an id seen twice must carry the same fingerprint (then kept once)."""
    df = pd.concat([s.episodes for s in sources], ignore_index=True)
    dup = df.duplicated("episode_id", keep="first")
    info = {"duplicates_dropped": int(dup.sum())}
    if dup.any():
        fp = df.groupby("episode_id")["fingerprint"].nunique()
        clash = fp[fp > 1]
        if len(clash):
            eid = clash.index[0]
            where = df.loc[df["episode_id"] == eid, "_root"].unique()
            raise MdnexError(f"episode {eid}", f"appears in {' and '.join(where[:2])} with different content "
                                               f"(fingerprints differ); cannot merge")
        df = df[~dup].reset_index(drop=True)
    return df, info


def _link_target(src_root: str, out_root: Path) -> str:
    """Path of ``src_root`` as stored in ``links``: relative to ``out_root`` when they share a drive."""
    try:
        return os.path.relpath(src_root, out_root.resolve())
    except ValueError:
        return src_root


def _materialise(src_dir: Path, dst_dir: Path) -> None:
    """Hard-link every file of an episode folder (copy when linking is impossible)."""
    dst_dir.mkdir(parents=True)
    for p in sorted(src_dir.iterdir()):
        if not p.is_file():
            continue
        try:
            os.link(p, dst_dir / p.name)
        except OSError as e:
            if e.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP):
                raise
            shutil.copy2(p, dst_dir / p.name)


def _read_meta(root: str, eid: str) -> dict:
    p = paths.episode_dir(Path(root), eid) / paths.EPISODE_META
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise MdnexError(p, f"unreadable episode meta ({e})") from None


def split_assignment_digest(episode_ids, splits) -> str:
    """sha256 over sorted (episode_id, split): identifies a split assignment."""
    h = hashlib.sha256()
    for eid, s in sorted(zip(episode_ids, splits)):
        h.update(f"{eid}:{s}\n".encode())
    return h.hexdigest()


def write_dataset(selected: pd.DataFrame, out: Path, mode: str, command: str, extra: dict,
                  overwrite: bool = False, card: bool = True) -> dict:
    """Write ``selected`` (episodes rows + ``_root``) as a new dataset at ``out``. Returns the manifest."""
    if mode not in MODES:
        raise MdnexError("--mode", f"unknown mode {mode!r} (link or copy)")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise MdnexError(out, "output folder exists and is not empty (use --overwrite to replace it)")
        if not (out / paths.MANIFEST).exists():
            raise MdnexError(out, "refusing to overwrite a folder that is not an mdnex dataset")
    srcs = {Path(r) for r in selected["_root"].unique()}
    if out.exists() and any(out.resolve() == s or out.resolve() in s.parents for s in srcs):
        raise MdnexError(out, "output folder is one of the input datasets")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = fresh_tmp_dir(out)
    try:
        metas, links = [], {}
        for eid, root, split in zip(selected["episode_id"], selected["_root"], selected["split"]):
            meta = _read_meta(root, eid)
            row = dict(meta["row"])
            row["split"] = split
            metas.append({"row": row, "stats": meta.get("stats", {})})
            if mode == "link":
                # relative to the final folder: tmp is its sibling, so the same relative path holds
                links[eid] = _link_target(root, out.parent / out.name)
            else:
                _materialise(paths.episode_dir(Path(root), eid), paths.episode_dir(tmp, eid))
        order = np.argsort([m["row"]["episode_id"] for m in metas], kind="stable")
        metas = [metas[i] for i in order]
        extra = dict(extra)
        extra["split_assignment_sha256"] = split_assignment_digest(
            [m["row"]["episode_id"] for m in metas], [m["row"]["split"] for m in metas])
        write_episodes_table(tmp, [m["row"] for m in metas])
        manifest = build_manifest(metas, command, links=links or None, failed=0, extra=extra)
        write_json_atomic(tmp / paths.MANIFEST, manifest)
        if card:
            write_data_card(tmp, name=out.name)
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def recipe_digest(sources: list[Source], selection: Selection, split: SplitSpec | None, mode: str,
                  preset: str | None) -> str:
    """sha256 identifying what a subset is built from (input fingerprints) and how."""
    recipe = {"inputs": [s.manifest.get("fingerprint") for s in sources], "selection": selection.describe(),
              "split": split.describe() if split else None, "mode": mode, "preset": preset,
              "package_version": __version__}
    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()


def _existing_recipe(out: Path) -> str | None:
    try:
        return json.loads((out / paths.MANIFEST).read_text()).get("subset", {}).get("recipe_sha256")
    except (OSError, ValueError, AttributeError):
        return None


def plan_subset(sources: list[Source], selection: Selection, split: SplitSpec | None, mode: str = "link",
                preset: str | None = None) -> tuple[pd.DataFrame, dict]:
    """The selected (and split) episodes rows with ``_root``, and the manifest record; writes nothing."""
    merged, merge_info = merge_sources(sources)
    chosen = select(merged, selection).reset_index(drop=True)
    extra: dict = {"subset": {
        "inputs": [{"path": str(s.root), "fingerprint": s.manifest.get("fingerprint"),
                    "format_version": s.manifest.get("format_version"), "episodes": int(len(s.episodes))}
                   for s in sources],
        "selection": selection.describe(), "preset": preset, "mode": mode,
        "selected_episodes": int(len(chosen)),
        "recipe_sha256": recipe_digest(sources, selection, split, mode, preset), **merge_info,
    }}
    if selection.exclude_tags:
        extra["subset"]["excluded_by_tag"] = excluded_by_tag(merged, selection)
    if split is not None:
        res = assign_splits(chosen, split)
        chosen = chosen.assign(split=res.split)
        extra["split"] = res.report
    bad = set(chosen["split"]) - set(C.SPLITS)
    if bad:
        raise MdnexError("split", f"unknown split value {sorted(bad)[0]!r}")
    return chosen, extra


def make_subset(inputs: list[str | os.PathLike], out: str | os.PathLike, selection: Selection = Selection(),
                split: SplitSpec | None = None, mode: str = "link", command: str = "mdnex subset",
                preset: str | None = None, overwrite: bool = False, reuse: bool = False) -> dict:
    """Merge ``inputs``, select, optionally split, and write ``out``. Returns its manifest.

    ``reuse``: an existing ``out`` built by the same recipe from the same inputs is kept as is
    (a rerun of a pipeline costs nothing); otherwise ``overwrite`` decides.
    """
    sources = load_sources(list(inputs))
    out = Path(out)
    if reuse and _existing_recipe(out) == recipe_digest(sources, selection, split, mode, preset):
        return read_manifest(out)
    chosen, extra = plan_subset(sources, selection, split, mode, preset)
    return write_dataset(chosen, out, mode, command, extra, overwrite=overwrite)
