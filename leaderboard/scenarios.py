"""Per-scenario results: SR, SPL and collision rate with 95% CIs for each scenario type.

A run's per-episode results are joined on ``episode_id`` with the ``scenario`` column of the
evaluated dataset's ``episodes.parquet`` (matched by dataset fingerprint). Rows, in order:

* one per interactive type (:data:`mdnex.constants.SCENARIO_TYPES`), always listed, a type
  without episodes shows ``—``; any other label found in the table follows;
* ``interactive``: every episode of one of those types together;
* ``nominal``: labelled episodes without such an interaction;
* ``unlabelled``: episodes of sources without scenario tags (real logs), only when present;
* ``all``: every scored episode (equals the run's headline).

Per-episode values are the benchmark's own (:func:`mdnex.metrics.aggregate.episode_values` on
the evaluator's outcome records, under the bundled rules file of the run's rules hash
(:attr:`ModelResult.rules`); without one, the success, SPL and collision flags of
``ModelResult.outcomes``), and the CIs come from :func:`mdnex.metrics.bootstrap.cluster_bootstrap`
with the rules' resample count, level and seed: logs are resampled whole, within each row's
episodes. The ``all`` row thus repeats the headline value and CI of ``summary.json``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.io.reader import Dataset
from mdnex.leaderboard.results import ModelResult, group_compatible
from mdnex.leaderboard.tables import (
    DASH,
    Table,
    _check_mixed,
    _group_meta,
    _group_title,
    _several_tracks,
    _sr_order,
    fmt_ci,
    fmt_value,
)
from mdnex.metrics.aggregate import episode_values
from mdnex.metrics.bootstrap import BootstrapSettings, cluster_bootstrap, rules_settings
from mdnex.metrics.config import metric_config

SCENARIO_COLUMN = "scenario"
INTERACTIVE = "interactive"
ALL = "all"
METRICS = ("sr", "spl", "collision_rate")
AGGREGATE_ROWS = (INTERACTIVE, ALL)
"""Rows that pool several labels."""
SCENARIO_NOTE = ("per scenario type of the dataset's episodes table; 'interactive' pools the "
                 f"{len(C.SCENARIO_TYPES)} interactive types; CIs: log-clustered bootstrap within each row's "
                 "episodes (the rules' resamples, level and seed); '—': no episode of that type")


@dataclass(frozen=True)
class ScenarioRow:
    """One scenario row of one run: episode count, metric values and their CIs (None without episodes)."""

    scenario: str
    episodes: int
    values: dict
    ci95: dict

    def __post_init__(self) -> None:
        if self.episodes < 0:
            raise ValueError("ScenarioRow.episodes must be >= 0")
        if set(self.values) != set(METRICS) or set(self.ci95) != set(METRICS):
            raise ValueError(f"ScenarioRow: values and ci95 must hold {METRICS}")

    @property
    def aggregate(self) -> bool:
        """True for the pooled rows (``interactive``, ``all``)."""
        return self.scenario in AGGREGATE_ROWS


# --- labels --------------------------------------------------------------------------------------

def scenario_labels(episodes: pd.DataFrame) -> pd.DataFrame:
    """``episode_id``, ``scenario``, ``log_id`` of an episodes table; a table without the column (an
    older format) or a null value reads as ``unlabelled``."""
    if "episode_id" not in episodes.columns:
        raise MdnexError("episodes table", "no episode_id column")
    out = pd.DataFrame({"episode_id": episodes["episode_id"].astype(str)})
    scen = episodes[SCENARIO_COLUMN] if SCENARIO_COLUMN in episodes.columns else pd.Series(None, index=episodes.index)
    scen = scen.where(scen.notna() & (scen.astype(str) != ""), C.SCENARIO_UNLABELLED)
    out[SCENARIO_COLUMN] = scen.astype(str).to_numpy()
    out["log_id"] = episodes["log_id"].astype(str).to_numpy() if "log_id" in episodes.columns else ""
    return out.drop_duplicates("episode_id").reset_index(drop=True)


def load_scenarios(data: str | Path) -> tuple[str, pd.DataFrame]:
    """(fingerprint, :func:`scenario_labels`) of the dataset folder ``data``."""
    ds = Dataset(data)
    return ds.fingerprint, scenario_labels(ds.episodes)


def row_order(labels) -> list[str]:
    """Display order of the rows for the labels present (see the module docstring)."""
    present = set(labels)
    other = sorted(present - set(C.SCENARIO_VALUES))
    tail = [C.SCENARIO_NOMINAL] + ([C.SCENARIO_UNLABELLED] if C.SCENARIO_UNLABELLED in present else [])
    return [*C.SCENARIO_TYPES, *other, INTERACTIVE, *tail, ALL]


# --- per-episode values --------------------------------------------------------------------------

def bootstrap_settings(r: ModelResult) -> BootstrapSettings:
    """(resamples, level, seed) of the run's rules (the default rules when its file is not bundled)."""
    return rules_settings(r.rules)


def episode_table(r: ModelResult) -> pd.DataFrame:
    """``episode_id``, ``log_id`` and one column per metric (0/1 indicators, SPL) of every scored episode."""
    rules = r.rules
    decoded = r.episode_outcomes if rules is not None else None
    if decoded:
        outs = list(decoded.values())
        vals = episode_values(outs, metric_config(rules))
        return pd.DataFrame({"episode_id": [str(e) for e in decoded], "log_id": [str(o.log_id) for o in outs],
                             **{m: vals[m] for m in METRICS}})
    o = r.outcomes
    return pd.DataFrame({"episode_id": o["episode_id"].astype(str).to_numpy(),
                         "log_id": o["log_id"].astype(str).to_numpy(),
                         "sr": o["success"].astype(float).to_numpy(),
                         "spl": pd.to_numeric(o["spl"], errors="coerce").to_numpy(float),
                         "collision_rate": pd.to_numeric(o["collision"], errors="coerce").to_numpy(float)})


def _row(name: str, sub: pd.DataFrame, settings: BootstrapSettings) -> ScenarioRow:
    n = len(sub)
    values: dict = dict.fromkeys(METRICS)
    ci: dict = dict.fromkeys(METRICS)
    if n:
        arrays = {m: sub[m].to_numpy(float) for m in METRICS}
        masks = {m: np.isfinite(a) for m, a in arrays.items()}
        clusters = sub["cluster"].to_numpy()
        if all(mk.all() for mk in masks.values()):  # one bootstrap for all metrics, as the evaluator does
            boot = cluster_bootstrap(arrays, clusters, settings)
        else:  # unknown values (e.g. no collision flag) leave their episodes out of that metric only
            boot = {}
            for m, a in arrays.items():
                if masks[m].any():
                    boot.update(cluster_bootstrap({m: a[masks[m]]}, clusters[masks[m]], settings))
        for m, a in arrays.items():
            if masks[m].any():
                values[m] = float(a[masks[m]].mean())
                lo, hi = boot[m]
                ci[m] = (lo, hi) if math.isfinite(lo) and math.isfinite(hi) else None
    return ScenarioRow(name, n, values, ci)


def scenario_metrics(r: ModelResult, episodes: pd.DataFrame) -> list[ScenarioRow]:
    """The per-scenario rows of one closed-loop run; ``episodes``: the dataset's episodes table (or
    :func:`scenario_labels` of it). Episodes missing from the table count as ``unlabelled``."""
    if r.open_loop_only:
        raise MdnexError(r.path, "an open-loop run has no per-scenario closed-loop metrics")
    labels = scenario_labels(episodes)
    ev = episode_table(r).merge(labels.rename(columns={"log_id": "table_log_id"}), on="episode_id", how="left")
    ev[SCENARIO_COLUMN] = ev[SCENARIO_COLUMN].fillna(C.SCENARIO_UNLABELLED).astype(str)
    cluster = ev["log_id"].where(ev["log_id"] != "", ev["table_log_id"].fillna(""))
    ev["cluster"] = cluster.where(cluster != "", ev["episode_id"]).astype(str)  # no log id: its own cluster
    settings = bootstrap_settings(r)
    interactive = ev[SCENARIO_COLUMN].isin(C.SCENARIO_TYPES)
    rows = []
    for name in row_order(ev[SCENARIO_COLUMN]):
        sub = ev if name == ALL else ev[interactive] if name == INTERACTIVE else ev[ev[SCENARIO_COLUMN] == name]
        rows.append(_row(name, sub, settings))
    return rows


# --- tables --------------------------------------------------------------------------------------

def _episodes_for(g: list[ModelResult], episodes: Mapping[str, pd.DataFrame]) -> pd.DataFrame:
    fp = g[0].dataset_fingerprint
    if fp not in episodes:
        raise MdnexError(g[0].path, f"per-scenario results need the evaluated dataset (fingerprint {fp[:12]}); "
                                    "give its folder (--data)")
    return episodes[fp]


def _groups(results: list[ModelResult], refuse_mixed: bool) -> list[list[ModelResult]]:
    groups = group_compatible([r for r in results if not r.open_loop_only])
    _check_mixed(groups, refuse_mixed)
    return [sorted(g, key=lambda r: (r.privileged, *_sr_order(r))) for g in groups]


def scenario_tables(results: list[ModelResult], episodes: Mapping[str, pd.DataFrame], refuse_mixed: bool = False,
                    title: str = "MD-NEX Outdoor-Driving, per scenario") -> list[Table]:
    """One table per compatible group (rules, dataset, agent mode, track), one row per model and
    scenario with SR / SPL / CR and 95% CIs; privileged (oracle) models last, in their own section.

    ``episodes``: dataset fingerprint -> its episodes table (:func:`load_scenarios`)."""
    groups = _groups(results, refuse_mixed)
    several = _several_tracks(groups)
    cols = ("Model", "Scenario", "Episodes", "SR % [95% CI]", "SPL [95% CI]", "Collision rate [95% CI]")
    tables = []
    for g in groups:
        labels = scenario_labels(_episodes_for(g, episodes))
        cells, recs = [], []
        for r in g:
            for row in scenario_metrics(r, labels):
                v, ci = row.values, row.ci95
                cells.append((r.label, row.scenario, str(row.episodes), fmt_ci(v["sr"], ci["sr"], pct=True),
                              fmt_ci(v["spl"], ci["spl"]), fmt_ci(v["collision_rate"], ci["collision_rate"])))
                recs.append({"model": r.label, "privileged": r.privileged, "scenario": row.scenario,
                             "aggregate": row.aggregate, "episodes": row.episodes,
                             **{k: x for m in METRICS for k, x in ((m, v[m]), (f"{m}_ci95", ci[m]))},
                             "agents": r.agents, "track": r.track, "rules_version": r.rules_version,
                             "rules_hash": r.rules_hash, "dataset_fingerprint": r.dataset_fingerprint,
                             "source": str(r.path)})
        tables.append(Table(_group_title(title, g, len(groups) > 1, several), cols, tuple(cells), tuple(recs),
                            (SCENARIO_NOTE,), "scenarios", _group_meta(g)))
    return tables


def scenario_summary_tables(results: list[ModelResult], episodes: Mapping[str, pd.DataFrame],
                            title: str = "Per scenario: SR % / collision rate") -> list[Table]:
    """Compact view for a terminal: one row per model, one ``SR % / CR`` column per scenario row
    that has episodes in the group (no CIs; :func:`scenario_tables` has them), one table per
    compatible group."""
    groups = _groups(results, False)
    several = _several_tracks(groups)
    tables = []
    for g in groups:
        labels = scenario_labels(_episodes_for(g, episodes))
        per = [{row.scenario: row for row in scenario_metrics(r, labels)} for r in g]
        counts = {n: max(rows[n].episodes for rows in per) for n in per[0]} if per else {}
        names = [n for n, k in counts.items() if k]
        empty = [n for n, k in counts.items() if not k]
        cols = ("Model", *(f"{n} ({counts[n]})" for n in names))
        cells, recs = [], []
        for r, rows in zip(g, per):
            cells.append((r.label, *(DASH if not rows[n].episodes else
                                     f"{fmt_value(rows[n].values['sr'], pct=True)} / "
                                     f"{fmt_value(rows[n].values['collision_rate'], digits=2)}" for n in names)))
            recs.append({"model": r.label, "privileged": r.privileged, "agents": r.agents, "track": r.track,
                         **{f"{n}.{m}": rows[n].values[m] for n in names for m in ("sr", "collision_rate")}})
        notes = ["cells: SR % / collision rate; column heads give the episodes per scenario; "
                 "CIs in the per-scenario table"]
        if empty:
            notes.append("no episode of: " + ", ".join(empty))
        tables.append(Table(_group_title(title, g, len(groups) > 1, several), cols, tuple(cells), tuple(recs),
                            tuple(notes), "scenarios_summary", _group_meta(g)))
    return tables
