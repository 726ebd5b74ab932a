"""Loading ``mdnex evaluate`` output folders into typed, validated model results.

The one reader of results folders for the leaderboard: ``summary.json`` through
:func:`mdnex.eval.summary.read_summary` (a :class:`~mdnex.eval.summary.RunSummary`) and each
``episodes/<episode_id>.json`` through :func:`mdnex.eval.results.load_episode` (an
:class:`~mdnex.eval.results.EpisodeResult` whose outcome is the simulator's EpisodeOutcome);
the per-step Parquet (``STEPS_SCHEMA``) feeds the failure browser.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mdnex.errors import MdnexError
from mdnex.eval.config import EvalMode
from mdnex.eval.results import (
    EPISODES_DIR,
    EpisodeResult,
    ResultStatus,
    episode_paths,
    load_episode,
    read_json,
    read_steps,
)
from mdnex.eval.summary import RunSummary, read_summary
from mdnex.io.jsonsafe import finite_or_none
from mdnex.metrics.outcome import EpisodeOutcome
from mdnex.metrics.rules import RULES_DIR, load_rules
from mdnex.sim.contract import Track, track_of
from mdnex.sim.reactive import AgentMode

ABLATION_TAG = "ablation.json"
"""Optional sidecar written by ``mdnex ablate``: ``{"id": "A1", "label": ...}``."""

HEADLINE = ("sr", "spl", "collision_rate")


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b": value}; lists stay values."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


@dataclass(frozen=True)
class ModelResult:
    """One evaluated model: its ``summary.json`` plus per-episode outcomes.

    ``outcomes`` columns: ``episode_id`` (str), ``success`` (bool), ``spl`` (float),
    ``collision`` (0/1 float, NaN when the run's rules file is not installed), ``source``,
    ``log_id`` (str), ``infractions`` (list of infraction names), ``termination`` (str).
    ``episodes``: the scored episodes' records (steps not read), by episode id.
    """

    path: Path
    summary: RunSummary
    outcomes: pd.DataFrame = field(repr=False)
    label: str = ""
    episodes: Mapping[str, EpisodeResult] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        for k in () if self.open_loop_only else HEADLINE:
            v = self.metric(k)
            if v is None or not 0.0 <= v <= 1.0:
                raise MdnexError(self.path / "summary.json",
                                 f"{k} must be a number in [0, 1], got {self.summary.metrics.get(k)!r}")
        if not self.label:
            object.__setattr__(self, "label", self.model)

    def metric(self, name: str) -> float | None:
        """The aggregate ``name`` of the summary as a finite float, else None."""
        return finite_or_none(self.summary.metrics.get(name))

    @property
    def open_loop_only(self) -> bool:
        """An open-loop run: open-loop metrics, no SR / SPL / collision rate."""
        return self.summary.mode == EvalMode.OPEN_LOOP

    @property
    def model(self) -> str:
        m = self.summary.model
        return str(m.get("name") or "?") if isinstance(m, dict) else m

    @property
    def config_hash(self) -> str | None:
        m = self.summary.model
        return (m.get("config_hash") if isinstance(m, dict) else None) or self.summary.config_hash

    @property
    def privileged(self) -> bool:
        """True for an oracle that read the logged expert actions (e.g. the ``expert`` model).

        ``model.privileged``, else the summary's top-level copy; False when neither is recorded
        (results older than the flag). Such a result is shown in the tables for reference but never ranked.
        """
        m = self.summary.model
        flag = m.get("privileged") if isinstance(m, dict) else None
        return (self.summary.privileged if flag is None else flag) is True

    @property
    def rules_version(self) -> str:
        return str(self.summary.rules_version)

    @property
    def rules_hash(self) -> str:
        return str(self.summary.rules_hash)

    @property
    def dataset_fingerprint(self) -> str:
        return str(self.summary.dataset_fingerprint)

    @property
    def agents(self) -> str:
        """The agent mode of the closed loop (``log`` for results written before the mode existed)."""
        return self.summary.agents or AgentMode.LOG

    @property
    def track(self) -> str:
        """The benchmark track (``sensor``, ``perception-given``, ``privileged``; docs/plugins.md, "Tracks").

        ``RunSummary.track`` as the evaluator records it; for results written before tracks existed,
        derived from the model's declared inputs (``model["inputs"]``; none recorded: ``sensor``).
        A privileged result is always on the ``privileged`` track.
        """
        if self.privileged:
            return Track.PRIVILEGED
        if self.summary.track is not None:
            return self.summary.track
        m = self.summary.model
        inputs = m.get("inputs") if isinstance(m, dict) else None
        return track_of(inputs if isinstance(inputs, (list, tuple)) else ())

    @property
    def base_key(self) -> tuple[str, str, str, str]:
        """Rules version, rules file hash, dataset fingerprint and agent mode: what every table of one
        leaderboard must share (``--refuse-mixed``)."""
        return (self.rules_version, self.rules_hash, self.dataset_fingerprint, self.agents)

    @property
    def compat_key(self) -> tuple[str, str, str, str, str]:
        """Rows are comparable only when rules, rules file, dataset, agent mode and track all agree."""
        return self.base_key + (self.track,)

    @cached_property
    def ablation(self) -> dict | None:
        """The ``ablation.json`` sidecar, or None."""
        p = self.path / ABLATION_TAG
        return read_json(p) if p.exists() else None

    @cached_property
    def flat(self) -> dict[str, Any]:
        return flatten(self.summary.to_dict())

    @property
    def rules(self):
        """The bundled rules file with the run's rules hash, or None."""
        return bundled_rules().get(self.rules_hash)

    def ci95(self, name: str) -> tuple[float, float] | None:
        ci = self.summary.metrics.get(f"{name}_ci95")
        if isinstance(ci, (list, tuple)) and len(ci) == 2:
            lo, hi = finite_or_none(ci[0]), finite_or_none(ci[1])
            if lo is not None and hi is not None:
                return (lo, hi)
        return None

    @property
    def n_episodes(self) -> int:
        return len(self.outcomes) if self.summary.episodes is None else int(self.summary.episodes)

    def infraction_rates(self) -> dict[str, float]:
        """{infraction: share of episodes with it} of the summary's ``infractions``."""
        rates = {str(k): finite_or_none(v) for k, v in (self.summary.metrics.get("infractions") or {}).items()}
        return {k: v for k, v in rates.items() if v is not None}

    def trajectory(self, episode_id: str) -> pd.DataFrame | None:
        """Per-step table (``STEPS_SCHEMA``) of one episode, or None when not written."""
        p, _ = episode_paths(self.path, episode_id)
        return read_steps(p) if p.exists() else None

    @cached_property
    def episode_outcomes(self) -> dict[str, EpisodeOutcome] | None:
        """{episode_id: EpisodeOutcome} of the scored episodes, or None when there are none."""
        return {eid: r.outcome for eid, r in self.episodes.items()} or None

    def episode_record(self, episode_id: str) -> EpisodeResult | None:
        """The scored episode's record (None when it has none)."""
        return self.episodes.get(episode_id)


@lru_cache(maxsize=1)
def bundled_rules() -> dict:
    """{rules hash: Rules} of the rules files that ship with mdnex."""
    out = {}
    for p in sorted(Path(RULES_DIR).glob("*.yaml")):
        try:
            rules = load_rules(str(p))
        except (OSError, KeyError, ValueError, TypeError):
            continue
        out[rules.hash] = rules
    return out


def _collision_names(summary: RunSummary) -> frozenset[str] | None:
    """Infractions that count toward the collision rate under the run's rules (None when its rules
    file is not bundled: per-episode collision unknown)."""
    rules = bundled_rules().get(summary.rules_hash)
    return None if rules is None else frozenset(rules.collision_rate.counts)


def _outcome_row(res: EpisodeResult, collision_names: frozenset[str] | None) -> dict:
    o = res.outcome
    names = [i.name for i in o.infractions]
    return {
        "episode_id": res.episode_id,
        "success": bool(o.success),
        "spl": float(o.spl),
        "collision": np.nan if collision_names is None else float(bool(set(names) & collision_names)),
        "source": o.source,
        "log_id": o.log_id,
        "infractions": names,
        "termination": o.termination,
    }


_OUTCOME_COLUMNS = ["episode_id", "success", "spl", "collision", "source", "log_id", "infractions", "termination"]


def _scored_episodes(path: Path) -> dict[str, EpisodeResult]:
    """The closed-loop records of ``path/episodes`` (a JSON marks an episode done), without the ones
    the harness could not run (``error``: reported by the evaluator, not scored)."""
    ep_dir = path / EPISODES_DIR
    out: dict[str, EpisodeResult] = {}
    if not ep_dir.is_dir():
        return out
    for js in sorted(ep_dir.glob("*.json")):
        if js.name.startswith("."):
            continue
        res = load_episode(path, js.stem, steps=False)
        if res.status == ResultStatus.ERROR:
            continue
        if not isinstance(res.outcome, EpisodeOutcome):
            raise MdnexError(js, f"episode {res.episode_id}: a closed-loop record without an episode outcome")
        if res.episode_id in out:
            raise MdnexError(ep_dir, f"episode {res.episode_id} appears twice")
        out[res.episode_id] = res
    return out


def load_result(path: str | Path, label: str | None = None) -> ModelResult:
    """Read one ``mdnex evaluate`` output folder. Bad or missing files raise MdnexError."""
    path = Path(path)
    summary = read_summary(path)
    if summary.mode == EvalMode.OPEN_LOOP:  # per-episode records hold open-loop metrics, no outcome
        return ModelResult(path=path, summary=summary, outcomes=pd.DataFrame(columns=_OUTCOME_COLUMNS),
                           label=label or "")
    episodes = _scored_episodes(path)
    coll_names = _collision_names(summary)
    outcomes = pd.DataFrame([_outcome_row(r, coll_names) for r in episodes.values()], columns=_OUTCOME_COLUMNS)
    return ModelResult(path=path, summary=summary, outcomes=outcomes, label=label or "", episodes=episodes)


def _identity(r: ModelResult) -> tuple:
    return (r.model, r.config_hash, r.compat_key)


def merge_open_loop(results: list[ModelResult]) -> list[ModelResult]:
    """Fold each open-loop run into the closed-loop row of the same model, config, rules and
    dataset (its ``open_loop`` metrics become that row's); unmatched open-loop runs stay rows."""
    closed = {_identity(r): i for i, r in enumerate(results) if not r.open_loop_only}
    out = list(results)
    drop = set()
    for j, r in enumerate(results):
        if not r.open_loop_only or _identity(r) not in closed:
            continue
        i = closed[_identity(r)]
        c = out[i]
        metrics = {**c.summary.metrics, "open_loop": r.summary.metrics.get("open_loop", {})}
        out[i] = replace(c, summary=replace(c.summary, metrics=metrics, open_loop_results=str(r.path)))
        drop.add(j)
    return [r for k, r in enumerate(out) if k not in drop]


def load_results(paths) -> list[ModelResult]:
    """Load folders; open-loop runs merge into their closed-loop rows; a label that repeats within one
    rules / dataset / agent mode (:attr:`ModelResult.base_key`) gets the folder name. One model run in
    both agent modes keeps its name: the two runs never share a table (its title names the mode)."""
    results = merge_open_loop([load_result(p) for p in paths])
    seen: dict[tuple, int] = {}
    out = []
    for r in results:  # two runs of one model stay distinguishable
        n = seen.get((r.base_key, r.label), 0)
        seen[(r.base_key, r.label)] = n + 1
        out.append(r if n == 0 else replace(r, label=f"{r.label} ({r.path.name})"))
    return out


def group_compatible(results: list[ModelResult]) -> list[list[ModelResult]]:
    """Results grouped by :attr:`ModelResult.compat_key` (rules version, rules hash, dataset
    fingerprint, agent mode, track), first-seen order: one group per table.

    Privileged (oracle) results are on no ranked track: each joins, after the others, every group
    of its rules, dataset and agent mode (so every track's table shows the oracle for reference);
    they form a group of their own only where no other result shares those.
    """
    bases: dict[tuple, dict[str, list[ModelResult]]] = {}
    oracles: dict[tuple, list[ModelResult]] = {}
    for r in results:
        tracks = bases.setdefault(r.base_key, {})
        if r.privileged:
            oracles.setdefault(r.base_key, []).append(r)
        else:
            tracks.setdefault(r.track, []).append(r)
    out = []
    for base, tracks in bases.items():
        extra = oracles.get(base, [])
        out += [g + extra for g in tracks.values()] if tracks else [extra]
    return out
