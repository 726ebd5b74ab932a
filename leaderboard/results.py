"""Loading ``mdnex evaluate`` output folders into typed, validated model results.

A results folder holds ``summary.json`` (aggregate metrics, rules version and hash,
dataset fingerprint, model id) and ``episodes/`` with one outcome per episode
(``<episode_id>.json`` and/or ``<episode_id>.parquet``). Outcomes carry at least the
episode id and a success flag; the trajectory Parquet (per query step) feeds the
failure browser.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from mdnex.errors import MdnexError
from mdnex.sim.contract import TRACK_PRIVILEGED, TRACKS, track_of

SUMMARY = "summary.json"
EPISODES_DIR = "episodes"
ABLATION_TAG = "ablation.json"
"""Optional sidecar written by ``mdnex ablate``: ``{"id": "A1", "label": ...}``."""

REQUIRED_SUMMARY = ("rules_version", "rules_hash", "dataset_fingerprint", "model")
OPEN_LOOP = "open-loop"
HEADLINE = ("sr", "spl", "collision_rate")

_SUCCESS_KEYS = ("success", "succeeded", "is_success")
_SPL_KEYS = ("spl",)
_COLLISION_KEYS = ("collision", "collided", "is_collision", "any_collision")


def _finite_or_none(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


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

    ``outcomes`` columns: ``episode_id`` (str), ``success`` (bool), ``spl`` (float, NaN if
    unknown), ``collision`` (bool or NaN), ``source``, ``log_id`` (str, "" if unknown),
    ``infractions`` (list of infraction names), ``termination`` (str).
    """

    path: Path
    summary: dict
    outcomes: pd.DataFrame = field(repr=False)
    label: str = ""

    def __post_init__(self) -> None:
        required = REQUIRED_SUMMARY + (() if self.open_loop_only else HEADLINE)
        missing = [k for k in required if k not in self.summary]
        if missing:
            raise MdnexError(self.path / SUMMARY, f"missing keys {missing}")
        for k in () if self.open_loop_only else HEADLINE:
            v = _finite_or_none(self.summary[k])
            if v is None or not 0.0 <= v <= 1.0:
                raise MdnexError(self.path / SUMMARY, f"{k} must be a number in [0, 1], got {self.summary[k]!r}")
        flag = self._privileged_flag()
        if flag is not None and not isinstance(flag, bool):
            raise MdnexError(self.path / SUMMARY, f"model.privileged must be true or false, got {flag!r}")
        track = self.summary.get("track")
        if track is not None and track not in TRACKS:
            raise MdnexError(self.path / SUMMARY, f"track must be one of {', '.join(TRACKS)}, got {track!r}")
        if not self.label:
            object.__setattr__(self, "label", self.model)

    @property
    def open_loop_only(self) -> bool:
        """An open-loop run: open-loop metrics, no SR / SPL / collision rate."""
        return self.summary.get("mode") == OPEN_LOOP

    @property
    def model(self) -> str:
        m = self.summary["model"]
        if isinstance(m, dict):
            return str(m.get("name") or m.get("id") or "?")
        return str(m)

    def _privileged_flag(self) -> Any:
        """The raw ``privileged`` value: ``summary["model"]["privileged"]``, else the summary's
        top-level copy the evaluator also writes, else None (results older than the flag)."""
        m = self.summary.get("model")
        if isinstance(m, dict) and m.get("privileged") is not None:
            return m["privileged"]
        return self.summary.get("privileged")

    @property
    def privileged(self) -> bool:
        """True for an oracle that read the logged expert actions (e.g. the ``expert`` model).

        Such a result is shown in the tables for reference but never ranked; False when the
        summary carries no flag.
        """
        return self._privileged_flag() is True

    @property
    def rules_version(self) -> str:
        return str(self.summary["rules_version"])

    @property
    def rules_hash(self) -> str:
        return str(self.summary["rules_hash"])

    @property
    def dataset_fingerprint(self) -> str:
        return str(self.summary["dataset_fingerprint"])

    @property
    def agents(self) -> str:
        """The agent mode of the closed loop (``log`` for results written before the mode existed)."""
        return str(self.summary.get("agents") or "log")

    @property
    def track(self) -> str:
        """The benchmark track (``sensor``, ``perception-given``, ``privileged``; docs/plugins.md, "Tracks").

        ``summary["track"]`` as the evaluator records it; for results written before tracks existed,
        derived from the model's declared inputs (``summary["model"]["inputs"]``; none recorded:
        ``sensor``). A privileged result is always on the ``privileged`` track.
        """
        if self.privileged:
            return TRACK_PRIVILEGED
        t = self.summary.get("track")
        if t is not None:
            return str(t)
        m = self.summary.get("model")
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
        p = self.path / ABLATION_TAG
        if p.exists():
            return json.loads(p.read_text())
        a = self.summary.get("ablation")
        return {"id": str(a)} if a else None

    @cached_property
    def flat(self) -> dict[str, Any]:
        return flatten(self.summary)

    def ci95(self, name: str) -> tuple[float, float] | None:
        ci = self.summary.get(f"{name}_ci95")
        if isinstance(ci, (list, tuple)) and len(ci) == 2:
            lo, hi = _finite_or_none(ci[0]), _finite_or_none(ci[1])
            if lo is not None and hi is not None:
                return (lo, hi)
        return None

    @property
    def n_episodes(self) -> int:
        n = self.summary.get("episodes")
        if isinstance(n, (int, float)) and not isinstance(n, bool):
            return int(n)
        if isinstance(n, (list, dict)):
            return len(n)
        return len(self.outcomes)

    def infraction_rates(self) -> dict[str, float]:
        inf = self.summary.get("infractions") or {}
        out = {}
        for k, v in inf.items():
            if isinstance(v, dict):  # {"rate": ..} or {"episode_rate": ..}
                v = v.get("rate", v.get("episode_rate"))
            f = _finite_or_none(v)
            if f is not None:
                out[str(k)] = f
        return out

    def trajectory(self, episode_id: str) -> pd.DataFrame | None:
        """Per-step Parquet of one episode (the evaluator's), or None when not written."""
        p = self.path / EPISODES_DIR / f"{episode_id}.parquet"
        if not p.exists():
            return None
        try:
            return pq.read_table(p).to_pandas()
        except Exception as e:  # noqa: BLE001 - any decode failure is a bad file
            raise MdnexError(p, f"unreadable Parquet: {e}") from e

    @cached_property
    def episode_outcomes(self) -> dict | None:
        """{episode_id: mdnex.metrics EpisodeOutcome} decoded from the evaluator's records, or None
        when the records do not hold decodable outcomes (e.g. hand-written results)."""
        try:
            from mdnex.eval.codec import decode
            from mdnex.metrics.outcome import EpisodeOutcome
        except ImportError:
            return None
        out = {}
        for eid in self.outcomes["episode_id"]:
            enc = self.episode_record(eid).get("outcome")
            if enc is None:
                return None
            try:
                oc = decode(enc)
            except (MdnexError, ValueError, TypeError, KeyError):
                return None
            if not isinstance(oc, EpisodeOutcome):
                return None
            out[eid] = oc
        return out or None

    def episode_record(self, episode_id: str) -> dict:
        """The episode's JSON outcome (``{}`` when absent)."""
        p = self.path / EPISODES_DIR / f"{episode_id}.json"
        if not p.exists():
            return {}
        return _read_json(p)


def _read_json(p: Path) -> dict:
    try:
        obj = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MdnexError(p, f"invalid JSON: {e}") from e
    if not isinstance(obj, dict):
        raise MdnexError(p, "expected a JSON object")
    return obj


def pick(d: dict, keys: tuple[str, ...]):
    """First non-null of ``keys`` in ``d`` or in its nested ``summary`` / ``outcome`` record."""
    for k in keys:
        if k in d and d[k] is not None:
            return d[k]
    for nested in ("summary", "outcome"):  # the evaluator nests the outcome's fields
        sub = d.get(nested)
        if isinstance(sub, dict):
            if "fields" in sub and isinstance(sub["fields"], dict):
                sub = sub["fields"]
            v = pick(sub, keys)
            if v is not None:
                return v
    return None


def _infraction_names(v) -> list[str]:
    if v is None:
        return []
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except json.JSONDecodeError:
            return [v] if v else []
    if isinstance(v, dict):
        return [str(k) for k, n in v.items() if n]
    if isinstance(v, np.ndarray):
        v = v.tolist()
    names = []
    for item in v:
        if isinstance(item, dict):
            n = item.get("name") or item.get("kind") or item.get("type")
            if n:
                names.append(str(n))
        elif item is not None:
            names.append(str(item))
    return names


def _collision_names(summary: dict) -> frozenset[str] | None:
    """Infractions that count toward the collision rate under the summary's rules (if installed)."""
    try:
        from mdnex.metrics.rules import load_rules

        rules = load_rules()
    except Exception:  # noqa: BLE001 - no rules available: leave per-episode collision unknown
        return None
    if rules.hash != str(summary.get("rules_hash")):
        return None
    counts = rules.collision_rate.counts
    return frozenset(counts) if counts else None


def _outcome_row(eid: str, rec: dict, where: Path, collision_names: frozenset[str] | None = None) -> dict:
    succ = pick(rec, _SUCCESS_KEYS)
    if succ is None:
        raise MdnexError(where, f"episode {eid}: no success flag")
    spl = _finite_or_none(pick(rec, _SPL_KEYS))
    coll = pick(rec, _COLLISION_KEYS)
    infr = _infraction_names(pick(rec, ("infractions", "infraction_names")))
    if coll is None and collision_names is not None:
        coll = bool(set(infr) & collision_names)
    return {
        "episode_id": eid,
        "success": bool(succ),
        "spl": np.nan if spl is None else spl,
        "collision": np.nan if coll is None else float(bool(coll)),
        "source": str(pick(rec, ("source",)) or ""),
        "log_id": str(pick(rec, ("log_id",)) or ""),
        "infractions": infr,
        "termination": str(pick(rec, ("termination", "termination_reason", "reason")) or ""),
    }


def _outcomes_from_parquet(p: Path) -> dict | None:
    """Outcome fields from a per-episode Parquet whose columns (or first row) carry them."""
    try:
        pf = pq.ParquetFile(p)
    except Exception as e:  # noqa: BLE001
        raise MdnexError(p, f"unreadable Parquet: {e}") from e
    meta = pf.schema_arrow.metadata or {}
    for key in (b"outcome", b"mdnex.outcome"):
        if key in meta:
            try:
                return json.loads(meta[key])
            except json.JSONDecodeError as e:
                raise MdnexError(p, f"bad outcome metadata: {e}") from e
    names = set(pf.schema_arrow.names)
    if not names & set(_SUCCESS_KEYS):
        return None
    cols = [c for c in pf.schema_arrow.names if c in set(_SUCCESS_KEYS + _SPL_KEYS + _COLLISION_KEYS)
            | {"source", "log_id", "infractions", "termination", "termination_reason"}]
    t = pf.read(columns=cols).slice(0, 1).to_pylist()
    return t[0] if t else None


_OUTCOME_COLUMNS = ["episode_id", "success", "spl", "collision", "source", "log_id", "infractions", "termination"]


def load_result(path: str | Path, label: str | None = None) -> ModelResult:
    """Read one ``mdnex evaluate`` output folder. Bad or missing files raise MdnexError."""
    path = Path(path)
    if not (path / SUMMARY).is_file():
        raise MdnexError(path, f"not an evaluation folder (no {SUMMARY})")
    summary = _read_json(path / SUMMARY)
    rows = []
    if summary.get("mode") == OPEN_LOOP:  # per-episode records hold open-loop metrics, no outcome
        return ModelResult(path=path, summary=summary, outcomes=pd.DataFrame(columns=_OUTCOME_COLUMNS),
                           label=label or "")
    coll_names = _collision_names(summary)
    ep_dir = path / EPISODES_DIR
    if ep_dir.is_dir():
        ids = sorted({p.stem for p in ep_dir.iterdir()
                      if p.suffix in (".json", ".parquet") and not p.name.startswith(".")})
        for eid in ids:
            jp, pp = ep_dir / f"{eid}.json", ep_dir / f"{eid}.parquet"
            rec = _read_json(jp) if jp.exists() else None
            if rec is None or pick(rec, _SUCCESS_KEYS) is None:
                rec2 = _outcomes_from_parquet(pp) if pp.exists() else None
                rec = {**(rec or {}), **(rec2 or {})} if rec2 else rec
            if rec is None or rec.get("status") == "error":
                continue  # not evaluated (harness error): reported by the evaluator, not scored
            eid = str(rec.get("episode_id", eid))
            rows.append(_outcome_row(eid, rec, jp if jp.exists() else pp, coll_names))
    outcomes = pd.DataFrame(rows, columns=_OUTCOME_COLUMNS)
    if outcomes["episode_id"].duplicated().any():
        dup = outcomes.loc[outcomes["episode_id"].duplicated(), "episode_id"].iloc[0]
        raise MdnexError(ep_dir, f"episode {dup} appears twice")
    return ModelResult(path=path, summary=summary, outcomes=outcomes, label=label or "")


def _identity(r: ModelResult) -> tuple:
    m = r.summary["model"]
    cfg = m.get("config_hash") if isinstance(m, dict) else r.summary.get("config_hash")
    return (r.model, cfg, r.compat_key)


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
        summary = {**c.summary, "open_loop": r.summary.get("open_loop", {}), "open_loop_results": str(r.path)}
        out[i] = ModelResult(c.path, summary, c.outcomes, c.label)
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
        out.append(r if n == 0 else ModelResult(r.path, r.summary, r.outcomes, f"{r.label} ({r.path.name})"))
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
