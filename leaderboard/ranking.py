"""Ranks with statistical-tie bands from a paired, log-clustered bootstrap.

The benchmark's own paired bootstrap (``mdnex.metrics.aggregate.paired_runs``, under the
run's rules) is used when the evaluator's outcome records can be decoded; otherwise
:func:`paired_mean_diff` here, over the per-episode success flags. Both are
:func:`mdnex.metrics.bootstrap.paired_differences`: one random scheme, and resample count,
level and seed from the rules file (the default rules for the flags).

Model A is *significantly better* than B when the percentile interval (the rules' level, 95%)
of the paired bootstrap difference SR_A - SR_B (same resampled episodes for both) lies above 0.
Rank of a model = 1 + the number of models significantly better than it; models that
share a rank form a tie band (shown as ``2=``). Episodes of one log are resampled
together, as in the benchmark's confidence intervals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from mdnex.errors import MdnexError
from mdnex.metrics.aggregate import paired_runs
from mdnex.metrics.bootstrap import BootstrapSettings, PairedDiff, paired_differences, rules_settings
from mdnex.metrics.rules import load_rules


def paired_mean_diff(a: np.ndarray, b: np.ndarray, clusters: np.ndarray | None = None,
                     settings: BootstrapSettings | None = None) -> PairedDiff:
    """Paired (cluster) bootstrap of mean(a - b).

    a, b: (N,) per-episode values of two models on the same episodes (e.g. success 0/1).
    clusters: (N,) log ids, resampled with replacement keeping their episodes (None: one
    cluster per episode). settings: the default rules' when None.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError("paired_mean_diff: a and b must be (N,) arrays of one length")
    n = len(a)
    if n == 0:
        return PairedDiff(0.0, (0.0, 0.0), 1.0, 0)
    return paired_differences({"d": a}, {"d": b}, np.arange(n) if clusters is None else clusters,
                              settings or rules_settings())["d"]


def metrics_paired(a, b) -> PairedDiff | None:
    """SR difference of two ModelResults by ``mdnex.metrics``' paired bootstrap (the benchmark's
    resample count, level and seed), or None when their outcomes or rules are not available."""
    if a.rules_hash != b.rules_hash:
        return None
    rules = load_rules()
    if rules.hash != a.rules_hash:
        return None
    oa, ob = a.episode_outcomes, b.episode_outcomes
    if not oa or not ob:
        return None
    try:
        return paired_runs(list(oa.values()), list(ob.values()), rules, metrics=("sr",))["sr"]
    except ValueError:  # no common episode
        return None


@dataclass(frozen=True)
class Ranking:
    """rank[i] of model i; ``better[i][j]`` True when model i is significantly better than j."""

    labels: tuple[str, ...]
    rank: tuple[int, ...]
    better: tuple[tuple[bool, ...], ...]
    n_common: int

    def __post_init__(self) -> None:
        if not len(self.labels) == len(self.rank) == len(self.better):
            raise ValueError("Ranking: lengths differ")

    def rank_label(self, i: int) -> str:
        shared = sum(1 for r in self.rank if r == self.rank[i]) > 1
        return f"{self.rank[i]}=" if shared else str(self.rank[i])


def success_matrix(outcomes: list[pd.DataFrame],
                   where: str = "leaderboard") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(M, N) success of M models on their N common episodes, (N,) log ids, episode ids."""
    common = None
    for o in outcomes:
        ids = set(o["episode_id"])
        common = ids if common is None else common & ids
    ids = sorted(common or [])
    mats, logs = [], None
    for o in outcomes:
        s = o.set_index("episode_id").loc[ids]
        mats.append(s["success"].to_numpy(dtype=np.float64))
        if logs is None:
            lg = s["log_id"].astype(str).to_numpy()
            logs = np.where(lg == "", np.asarray(ids, dtype=object), lg)
    if not ids and outcomes:
        raise MdnexError(where, "the models share no evaluated episode; cannot rank")
    return np.vstack(mats) if mats else np.zeros((0, 0)), np.asarray(logs if logs is not None else []), ids


def rank_models(labels: list[str], outcomes: list[pd.DataFrame], pair=None) -> Ranking:
    """Rank by SR with tie bands from pairwise paired bootstraps over common episodes.

    ``pair(i, j)`` may return a :class:`PairedDiff` of model i minus j (e.g. from
    :func:`metrics_paired`); when it returns None the local bootstrap over ``outcomes`` is used.
    """
    m = len(labels)
    if m == 0:
        return Ranking((), (), (), 0)
    if any(len(o) == 0 for o in outcomes):
        raise MdnexError("leaderboard", "a result has no per-episode outcomes; cannot rank with ties")
    s, logs, ids = success_matrix(outcomes)
    better = np.zeros((m, m), dtype=bool)
    for i in range(m):
        for j in range(i + 1, m):
            d = pair(i, j) if pair is not None else None
            if d is None:
                d = paired_mean_diff(s[i], s[j], logs)
            if d.ci95[0] > 0.0:
                better[i, j] = True
            elif d.ci95[1] < 0.0:
                better[j, i] = True
    rank = 1 + better.sum(axis=0)
    return Ranking(tuple(labels), tuple(int(r) for r in rank),
                   tuple(tuple(bool(x) for x in row) for row in better), len(ids))
