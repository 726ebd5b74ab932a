"""Benchmark aggregates over episode outcomes: SR, SPL, collision rate, rates, CIs.

Confidence intervals resample whole logs (all windows of one log together), since
windows cut from one drive are not independent; percentile method (:mod:`mdnex.metrics.bootstrap`).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Sequence

import numpy as np

from mdnex.geometry.navroute import ROUTE_FALLBACK_TAG
from mdnex.io.jsonsafe import json_safe
from mdnex.metrics.bootstrap import PairedDiff, cluster_bootstrap, paired_differences, rules_settings
from mdnex.metrics.config import INFRACTIONS, MAJOR, MetricConfig, metric_config
from mdnex.metrics.outcome import EpisodeOutcome
from mdnex.metrics.rules import Rules
from mdnex.metrics.scene import OFF_ROAD_NOT_JUDGED_TAG


def collision_flag(o: EpisodeOutcome, cfg: MetricConfig) -> bool:
    """Headline collision rate indicator: any contact or traffic-rule violation (``collision_rate.counts``)."""
    return any(i.name in cfg.collision_rate_counts for i in o.infractions)


def episode_values(outcomes: Sequence[EpisodeOutcome], cfg: MetricConfig) -> dict[str, np.ndarray]:
    """Per-episode indicator / score arrays (N,) behind every aggregate."""
    vals = {
        "sr": np.array([o.success for o in outcomes], np.float64),
        "spl": np.array([o.spl for o in outcomes], np.float64),
        "collision_rate": np.array([collision_flag(o, cfg) for o in outcomes], np.float64),
        "cr_contact": np.array([o.has("CONTACT") for o in outcomes], np.float64),
        "cr_at_fault": np.array([o.has("AT_FAULT_COLLISION") for o in outcomes], np.float64),
    }
    return vals


def _rates(outcomes: Sequence[EpisodeOutcome], cfg: MetricConfig) -> dict:
    v = episode_values(outcomes, cfg)
    return {"episodes": len(outcomes), **{k: float(a.mean()) if len(a) else float("nan") for k, a in v.items()}}


def _macro(groups: dict[str, list[EpisodeOutcome]], cfg: MetricConfig) -> dict:
    per = {g: _rates(os_, cfg) for g, os_ in sorted(groups.items())}
    macro = {m: float(np.mean([p[m] for p in per.values()])) if per else float("nan")
             for m in ("sr", "spl", "collision_rate")}
    return {"groups": per, "macro": macro}


def summarize(outcomes: Sequence[EpisodeOutcome], rules: Rules, dataset_fingerprint: str, model: str | dict) -> dict:
    """The benchmark summary of one model on one dataset (the evaluator writes it as summary.json)."""
    cfg = metric_config(rules)
    outcomes = list(outcomes)
    n = len(outcomes)
    vals = episode_values(outcomes, cfg)
    ci = cluster_bootstrap(vals, [o.log_id for o in outcomes], rules_settings(rules))
    km = sum(o.path_length_m for o in outcomes) / 1000.0
    events = Counter(i.name for o in outcomes for i in o.infractions)
    by_source: dict[str, list] = defaultdict(list)
    by_tag: dict[str, list] = defaultdict(list)
    for o in outcomes:
        by_source[o.source].append(o)
        for t in o.tags:
            by_tag[t].append(o)
    out = {
        "episodes": n,
        "logs": len({o.log_id for o in outcomes}),
    }
    for name in ("sr", "spl", "collision_rate", "cr_contact", "cr_at_fault"):
        a = vals[name]
        out[name] = float(a.mean()) if n else float("nan")
        out[f"{name}_ci95" if cfg.ci_level == 0.95 else f"{name}_ci"] = ci[name]
        out[f"{name}_std"] = float(a.std(ddof=1)) if n > 1 else None  # undefined for one episode
    out.update({
        "infractions": {name: (sum(o.has(name) for o in outcomes) / n if n else float("nan")) for name in INFRACTIONS},
        "infractions_major": {name: (sum(o.has(name, MAJOR) for o in outcomes) / n if n else float("nan"))
                              for name in INFRACTIONS},
        "events": {name: int(events.get(name, 0)) for name in INFRACTIONS},
        "events_per_km": {name: (events.get(name, 0) / max(km, 1e-3)) for name in INFRACTIONS},
        "km_driven": km,
        "terminations": dict(sorted(Counter(o.termination for o in outcomes).items())),
        "stale_share": float(np.mean([o.stale_share for o in outcomes])) if n else float("nan"),
        "log_inconsistent_steps": int(sum(o.log_inconsistent for o in outcomes)),
        "by_source": _macro(by_source, cfg),
        "by_tag": _macro(by_tag, cfg),
        "route_fallback": {src: sum(ROUTE_FALLBACK_TAG in o.tags for o in group) / len(group)
                           for src, group in sorted(by_source.items())},
        "off_road_not_judged": sum(OFF_ROAD_NOT_JUDGED_TAG in o.tags for o in outcomes),
        "rules_version": rules.version,
        "rules_hash": rules.hash,
        "dataset_fingerprint": dataset_fingerprint,
        "model": model,
    })
    return json_safe(out)


def paired_runs(a: Sequence[EpisodeOutcome], b: Sequence[EpisodeOutcome], rules: Rules,
               metrics: tuple[str, ...] = ("sr", "spl", "collision_rate")) -> dict[str, PairedDiff]:
    """A-minus-B differences of ``metrics`` on the episodes both runs ran, log-clustered paired bootstrap."""
    cfg = metric_config(rules)
    ia = {o.episode_id: o for o in a}
    ib = {o.episode_id: o for o in b}
    common = sorted(set(ia) & set(ib))
    if not common:
        raise ValueError("the two runs share no episode")
    va = episode_values([ia[e] for e in common], cfg)
    vb = episode_values([ib[e] for e in common], cfg)
    return paired_differences({m: va[m] for m in metrics}, vb, [ia[e].log_id for e in common],
                              rules_settings(rules))


def paired_bootstrap(a: Sequence[EpisodeOutcome], b: Sequence[EpisodeOutcome], rules: Rules,
                     metrics: tuple[str, ...] = ("sr", "spl", "collision_rate")) -> dict:
    """:func:`paired_runs` as JSON: {metric: {"delta", "ci95", "p_value"}, "episodes": n}; p is the
    two-sided share of resampled deltas on the other side of zero (doubled, capped at 1)."""
    diffs = paired_runs(a, b, rules, metrics)
    out: dict = {"episodes": next(iter(diffs.values())).n_episodes if diffs else 0}
    for m, d in diffs.items():
        out[m] = {"delta": d.delta, "ci95": list(d.ci95), "p_value": d.p_value}
    return out
