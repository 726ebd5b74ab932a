"""Deterministic train/val/test splits that never cut a log (or other group) in two.

Within each source (stratum) the groups are put in a seeded-hash order and each group
goes to the split whose episode-count error grows least (greedy L1 fit to the per-source
targets), so per-source proportions follow the ratios as closely as whole groups allow. An
optional test floor then moves whole groups
from train to test and records the move.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.subset.select import seeded_rank

GROUP_KEYS = {"log": "log_id", "episode": "episode_id", "location": "location", "source_id": "source_id"}
"""``--by`` choices and the episodes column each groups by."""


@dataclass(frozen=True)
class SplitSpec:
    """Split ratios (normalised), seed, grouping and an optional test floor [episodes]."""

    ratios: tuple[tuple[str, float], ...]
    seed: int = 0
    by: str = "log"
    stratify: str | None = "source"
    min_test_episodes: int = 0

    def __post_init__(self) -> None:
        if not self.ratios:
            raise MdnexError("--ratios", "no split given")
        names = [n for n, _ in self.ratios]
        if len(set(names)) != len(names):
            raise MdnexError("--ratios", f"a split is named twice: {','.join(names)}")
        for n, r in self.ratios:
            if n not in C.SPLITS or n == C.Split.UNASSIGNED:
                raise MdnexError("--ratios", f"unknown split {n!r} (use train, val, test)")
            if not (np.isfinite(r) and r >= 0):
                raise MdnexError("--ratios", f"ratio of {n} must be a non-negative number, got {r}")
        if sum(r for _, r in self.ratios) <= 0:
            raise MdnexError("--ratios", "ratios sum to zero")
        if self.by not in GROUP_KEYS:
            raise MdnexError("--by", f"unknown grouping {self.by!r} (known: {', '.join(GROUP_KEYS)})")
        if self.min_test_episodes < 0:
            raise MdnexError("--min-test-episodes", f"must be >= 0, got {self.min_test_episodes}")
        if self.min_test_episodes and C.Split.TEST not in names:
            raise MdnexError("--min-test-episodes", "needs a test split in --ratios")

    @property
    def fractions(self) -> dict[str, float]:
        total = sum(r for _, r in self.ratios)
        return {n: r / total for n, r in self.ratios}

    def describe(self) -> dict:
        return {"ratios": self.fractions, "seed": self.seed, "by": self.by, "stratify": self.stratify,
                "min_test_episodes": self.min_test_episodes}


def parse_ratios(text: str) -> tuple[tuple[str, float], ...]:
    """``"train=0.825,val=0.125,test=0.05"`` -> (("train", 0.825), ...); counts work too."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        name, eq, val = part.partition("=")
        try:
            if not eq:
                raise ValueError
            out.append((name.strip(), float(val)))
        except ValueError:
            raise MdnexError("--ratios", f"expected name=number, got {part!r}") from None
    return tuple(out)


@dataclass(frozen=True)
class SplitResult:
    """Per-episode split (aligned with the input rows) plus what happened, for the manifest."""

    split: np.ndarray
    report: dict = field(default_factory=dict)


def _targets(n: int, fractions: dict[str, float]) -> dict[str, int]:
    """Largest-remainder integer episode targets summing to ``n``."""
    names = list(fractions)
    raw = np.array([fractions[k] * n for k in names])
    base = np.floor(raw).astype(int)
    rest = n - int(base.sum())
    order = np.argsort(-(raw - base), kind="stable")
    base[order[:rest]] += 1
    return dict(zip(names, base.tolist()))


def _best_split(have: np.ndarray, target: np.ndarray, size: int) -> int:
    """Index of the split whose episode-count error |have - target| grows least by adding ``size``.

    Ties go to the split furthest below its target relative to the target, so a small split
    (test) gets a group as soon as it costs no more than giving it to train.
    """
    cost = np.abs(have + size - target) - np.abs(have - target)
    cost[target <= 0] = np.inf
    rel = np.where(target > 0, (target - have) / np.maximum(target, 1e-12), -np.inf)
    best = np.flatnonzero(np.isclose(cost, cost.min()))
    return int(best[np.argmax(rel[best])])


def assign_splits(df: pd.DataFrame, spec: SplitSpec) -> SplitResult:
    """Split ``df`` (an episodes table) by whole groups, stratified, deterministically."""
    if df.empty:
        raise MdnexError("split", "no episodes to split")
    key_col = GROUP_KEYS[spec.by]
    for col in {key_col, "episode_id", spec.stratify or "episode_id"}:
        if col not in df.columns:
            raise MdnexError("split", f"episodes table has no {col!r} column")
    keys = df[key_col].astype(object).where(df[key_col].notna(), df["episode_id"]).astype(str)
    # a group is (stratum, key): a log id shared by two sources stays apart per source
    strata = df[spec.stratify].astype(str) if spec.stratify else pd.Series("all", index=df.index)
    if spec.stratify:
        spanning = pd.DataFrame({"k": keys.to_numpy(), "s": strata.to_numpy()}).groupby("k")["s"].nunique()
        if (spanning > 1).any():
            bad = spanning[spanning > 1].index[0]
            raise MdnexError("split", f"group {bad!r} spans several {spec.stratify} values; "
                             f"it cannot be stratified by {spec.stratify}")
    fr = spec.fractions
    names = list(fr)
    split = np.empty(len(df), dtype=object)
    planned: dict[str, dict[str, int]] = {}
    groups = pd.DataFrame({"key": keys.to_numpy(), "stratum": strata.to_numpy(), "row": np.arange(len(df))})
    group_split: dict[tuple[str, str], str] = {}
    for stratum, g in groups.groupby("stratum", sort=True):
        sizes = g.groupby("key")["row"].size()
        order = np.argsort(seeded_rank(sizes.index.to_numpy(), spec.seed), kind="stable")
        target = _targets(int(sizes.sum()), fr)
        planned[str(stratum)] = target
        tvec = np.array([target[n] for n in names], dtype=float)
        hvec = np.zeros(len(names))
        for gi in order:
            key, size = sizes.index[gi], int(sizes.iloc[gi])
            j = _best_split(hvec, tvec, size)
            hvec[j] += size
            group_split[(str(stratum), key)] = names[j]
    split[:] = [group_split[(s, k)] for s, k in zip(groups["stratum"], groups["key"])]
    report = {"spec": spec.describe(), "planned_per_stratum": planned}
    if spec.min_test_episodes:
        split, moved = _enforce_test_floor(groups, split, spec)
        report["test_floor"] = moved
    counts = pd.Series(split).value_counts()
    report["counts"] = {n: int(counts.get(n, 0)) for n in names}
    return SplitResult(split=split, report=report)


def _enforce_test_floor(groups: pd.DataFrame, split: np.ndarray, spec: SplitSpec) -> tuple[np.ndarray, dict]:
    """Move whole train groups to test until test holds ``min_test_episodes``.

    Groups are taken round-robin over strata (seeded order within each), so the floor does
    not drain one source. Returns the new splits and the record of the deviation.
    """
    split = split.copy()
    need = spec.min_test_episodes
    have = int((split == C.Split.TEST).sum())
    record = {"min_test_episodes": need, "test_before": have, "moved_groups": [], "moved_episodes": 0}
    if have >= need:
        record["test_after"] = have
        return split, record
    train = groups[split == C.Split.TRAIN]
    queues = []
    for stratum, g in train.groupby("stratum", sort=True):
        sizes = g.groupby("key")["row"].size()
        order = np.argsort(seeded_rank(sizes.index.to_numpy(), spec.seed + 1), kind="stable")
        queues.append([(str(stratum), sizes.index[i]) for i in order])
    key_rows = groups.groupby(["stratum", "key"])["row"].apply(np.asarray)
    while have < need and any(queues):
        for q in queues:
            if not q or have >= need:
                continue
            stratum, key = q.pop(0)
            rows = key_rows.loc[(stratum, key)]
            split[rows] = C.Split.TEST.value
            have += len(rows)
            record["moved_groups"].append({"stratum": stratum, spec.by: key, "episodes": int(len(rows))})
            record["moved_episodes"] += int(len(rows))
    record["test_after"] = have
    if have < need:
        raise MdnexError("--min-test-episodes", f"only {have} episodes can reach test without cutting a "
                         f"group, fewer than the floor {need}")
    return split, record
