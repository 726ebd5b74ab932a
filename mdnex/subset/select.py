"""Row selection over an episodes table: expression, sources, excluded tags, split, limit and fraction.

Random choices (``limit``, ``fraction``) rank rows by a seeded hash of their ``episode_id``,
so a selection is the same whatever order the input rows come in.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.subset.expr import evaluate


@dataclass(frozen=True)
class Selection:
    """What to keep from the merged episodes table. ``None`` means no constraint."""

    where: str | None = None
    sources: tuple[str, ...] | None = None
    exclude_sources: tuple[str, ...] = ()
    exclude_tags: tuple[str, ...] = ()
    splits: tuple[str, ...] | None = None
    limit: int | None = None
    fraction: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name, vals in (("sources", self.sources or ()), ("exclude_sources", self.exclude_sources)):
            bad = [v for v in vals if v not in C.SOURCES]
            if bad:
                raise MdnexError(f"--{name.replace('_', '-')}", f"unknown source {bad[0]!r} "
                                 f"(known: {', '.join(C.SOURCES)})")
        bad = [v for v in (self.splits or ()) if v not in C.SPLITS]
        if bad:
            raise MdnexError("--split", f"unknown split {bad[0]!r} (known: {', '.join(C.SPLITS)})")
        if self.limit is not None and self.limit < 1:
            raise MdnexError("--limit", f"must be a positive count, got {self.limit}")
        if self.fraction is not None and not (0.0 < self.fraction <= 1.0):
            raise MdnexError("--fraction", f"must be in (0, 1], got {self.fraction}")
        if self.where is not None and not self.where.strip():
            raise MdnexError("--where", "empty expression")

    def describe(self) -> dict:
        """JSON-ready record of the selection for the manifest and the data card."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def seeded_rank(keys: pd.Series | np.ndarray, seed: int) -> np.ndarray:
    """(N,) uint64 pseudo-random key per string, a pure function of (seed, key)."""
    salt = f"{int(seed)}:".encode()
    vals = [int.from_bytes(hashlib.blake2b(salt + str(k).encode(), digest_size=8).digest(), "little")
            for k in np.asarray(keys, dtype=object)]
    return np.asarray(vals, dtype=np.uint64)


def _filter_mask(df: pd.DataFrame, sel: Selection) -> np.ndarray:
    """Rows passing the source, split and ``where`` filters (not the tag exclusion)."""
    mask = np.ones(len(df), dtype=bool)
    if sel.sources is not None:
        mask &= df["source"].isin(sel.sources).to_numpy()
    if sel.exclude_sources:
        mask &= ~df["source"].isin(sel.exclude_sources).to_numpy()
    if sel.splits is not None:
        mask &= df["split"].isin(sel.splits).to_numpy()
    if sel.where:
        mask &= evaluate(sel.where, df)
    return mask


def has_tag(df: pd.DataFrame, tag: str) -> np.ndarray:
    """(N,) bool: rows whose ``tags`` list holds ``tag``."""
    col = df["tags"] if "tags" in df.columns else pd.Series([()] * len(df), index=df.index)
    return np.array([tag in (list(t) if t is not None else ()) for t in col], dtype=bool)


def excluded_by_tag(df: pd.DataFrame, sel: Selection) -> dict[str, int]:
    """Per excluded tag, how many rows that pass the other filters carry it (and are left out)."""
    mask = _filter_mask(df, sel)
    return {t: int((mask & has_tag(df, t)).sum()) for t in sel.exclude_tags}


def select(df: pd.DataFrame, sel: Selection) -> pd.DataFrame:
    """Rows of ``df`` matching ``sel``, in the input order; empty is an error."""
    mask = _filter_mask(df, sel)
    for tag in sel.exclude_tags:
        mask &= ~has_tag(df, tag)
    out = df[mask]
    n_match = len(out)
    if n_match and (sel.fraction is not None or sel.limit is not None):
        k = n_match
        if sel.fraction is not None:
            k = max(1, int(round(sel.fraction * n_match)))
        if sel.limit is not None:
            k = min(k, sel.limit)
        if k < n_match:
            rank = seeded_rank(out["episode_id"], sel.seed)
            keep = np.zeros(n_match, dtype=bool)
            keep[np.argsort(rank, kind="stable")[:k]] = True
            out = out[keep]
    if out.empty:
        raise MdnexError("selection", f"no episode matches ({_why(df, sel)})")
    return out


def _why(df: pd.DataFrame, sel: Selection) -> str:
    parts = [f"{len(df)} episodes in the input"]
    if sel.sources is not None:
        parts.append(f"sources {','.join(sel.sources)}")
    if sel.exclude_sources:
        parts.append(f"excluding {','.join(sel.exclude_sources)}")
    if sel.exclude_tags:
        parts.append(f"excluding tags {','.join(sel.exclude_tags)}")
    if sel.splits is not None:
        parts.append(f"split {','.join(sel.splits)}")
    if sel.where:
        parts.append(f"where {sel.where!r}")
    return "; ".join(parts)
