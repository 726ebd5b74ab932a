"""Percentile bootstrap CIs of episode means and of paired differences, resampling whole logs.

Windows cut from one drive are not independent, so every interval resamples clusters (the
rules' ``aggregation.cluster``, ``log_id``) with replacement, keeping each cluster's episodes
together; the statistic is the pooled episode mean of the drawn clusters and the interval is
the percentile one.

One random scheme serves every caller (``summary.json``, the leaderboard's tie bands and
ablation deltas, the per-scenario tables, the bench): ``numpy.random.default_rng(seed)`` draws
an (R, K) matrix of cluster indices with ``integers(0, K)``, one row of K draws per resample.
The resample count R, the level and the seed are the rules' (:func:`rules_settings`). This is
the scheme the evaluator's ``*_ci95`` have always come from, so published summaries keep their
numbers; a multinomial draw of cluster counts has the same distribution but another random
stream, and would have changed them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mdnex.metrics.config import metric_config
from mdnex.metrics.rules import Rules


class BootstrapSettings(NamedTuple):
    """Resample count, two-sided confidence level in (0, 1) and the seed of the random generator."""

    resamples: int
    level: float
    seed: int


def rules_settings(rules: Rules | None = None) -> BootstrapSettings:
    """The ``aggregation`` settings of ``rules`` (the default rules when None)."""
    cfg = metric_config(rules)
    return BootstrapSettings(cfg.bootstrap_resamples, cfg.ci_level, cfg.bootstrap_seed)


@dataclass(frozen=True)
class PairedDiff:
    """Paired bootstrap of mean(a) - mean(b) over the same episodes; ``ci95`` at the settings' level."""

    delta: float
    ci95: tuple[float, float]
    p_value: float
    n_episodes: int

    def __post_init__(self) -> None:
        if self.n_episodes < 0 or not 0.0 <= self.p_value <= 1.0:
            raise ValueError("PairedDiff: bad n_episodes or p_value")

    @property
    def significant(self) -> bool:
        return self.ci95[0] > 0.0 or self.ci95[1] < 0.0


def resampled_means(values: Mapping[str, np.ndarray], clusters: Sequence, settings: BootstrapSettings
                    ) -> dict[str, np.ndarray]:
    """(R,) bootstrap distribution of the episode mean of each (N,) array of ``values``.

    ``clusters``: (N,) cluster (log) id of each episode, compared as strings; N > 0. Each
    resample draws as many clusters as there are; all arrays share the draws.
    """
    _, inv = np.unique(np.asarray(clusters, dtype=object).astype(str), return_inverse=True)
    inv = inv.reshape(-1)
    k = int(inv.max()) + 1
    r = settings.resamples
    draws = np.random.default_rng(settings.seed).integers(0, k, size=(r, k))
    # (R, K) how often each cluster is drawn in each resample
    mult = np.bincount((np.arange(r)[:, None] * k + draws).ravel(), minlength=r * k).reshape(r, k).astype(np.float64)
    n = mult @ np.bincount(inv, minlength=k).astype(np.float64)  # >= K: every cluster has an episode
    return {name: (mult @ np.bincount(inv, weights=v, minlength=k)) / n for name, v in values.items()}


def percentile_ci(stat: np.ndarray, level: float) -> tuple[float, float]:
    """(low, high) percentile interval of the (R,) bootstrap distribution ``stat``."""
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(stat, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def cluster_bootstrap(values: Mapping[str, np.ndarray], clusters: Sequence, settings: BootstrapSettings
                      ) -> dict[str, list[float]]:
    """{name: [low, high]}: percentile CI of the episode mean of each (N,) array; NaN without episodes."""
    if len(clusters) == 0:
        return {name: [math.nan, math.nan] for name in values}
    return {name: list(percentile_ci(stat, settings.level))
            for name, stat in resampled_means(values, clusters, settings).items()}


def paired_differences(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray], clusters: Sequence,
                       settings: BootstrapSettings) -> dict[str, PairedDiff]:
    """A-minus-B of each metric of ``a`` over the same N > 0 episodes (arrays (N,), ``clusters`` (N,)).

    Both runs share the resampled episodes. The p-value is two-sided: twice the share of
    resampled differences on either side of zero (the smaller), capped at 1.
    """
    if len(clusters) == 0:
        raise ValueError("paired bootstrap over no episode")
    diffs = {m: np.asarray(a[m], np.float64) - np.asarray(b[m], np.float64) for m in a}
    out = {}
    for m, stat in resampled_means(diffs, clusters, settings).items():
        p = min(1.0, 2.0 * min(float(np.mean(stat <= 0.0)), float(np.mean(stat >= 0.0))))
        out[m] = PairedDiff(float(diffs[m].mean()), percentile_ci(stat, settings.level), p, len(clusters))
    return out
