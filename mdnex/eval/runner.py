"""``mdnex evaluate``: resumable, distributed evaluation of a model plugin on a dataset.

Episodes are grouped into work items of ``batch_size`` (sorted ids, so the grouping, and
therefore every result, is the same for any worker count or executor). Each item builds
a fresh model, steps its episodes together and returns the results; the driver writes
them atomically as items complete, so an interrupted run loses at most the items in
flight and a rerun skips every episode already written. By default the model runs in a
sandbox child process per item (:mod:`mdnex.eval.sandbox`), so a plugin that hangs,
crashes or exits fails its episodes, not the run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm import tqdm

import mdnex
from mdnex.errors import MdnexError
from mdnex.eval.config import MODES, EvalConfig, EvalMode
from mdnex.eval.episodes import select_episode_ids
from mdnex.eval.guard import latency_budget_s
from mdnex.eval.loop import run_closed_loop, run_open_loop
from mdnex.eval.results import EpisodeResult, ResultStatus, check_run, read_result, write_episodes_table, write_result
from mdnex.eval.sandbox import SandboxedModel
from mdnex.eval.submission import write_submission
from mdnex.eval.summary import build_summary, write_summary
from mdnex.io.atomic import AtomicFile, write_json_atomic
from mdnex.io.training_lineage import train_overlap
from mdnex.io.validate import verify_episode
from mdnex.metrics.outcome import CAMERA_SOURCES
from mdnex.metrics.rules import load_rules
from mdnex.parallel import run_items
from mdnex.paths import TMP_PREFIX
from mdnex.plugin import ModelSpec
from mdnex.sim.contract import localisation_of, track_of
from mdnex.sim.reactive import AGENT_MODES, AgentMode

PREDICTIONS_FILE = "predictions.parquet"
"""Open-loop runs also write their answers as a submission (docs/submission.md)."""


@dataclass(frozen=True)
class EvalItem:
    """One work item: a group of episodes of one dataset, for one model and mode.

    ``sandbox``: run the plugin in a child process; ``query_timeout_s``: its hard limit per
    reset/act call [s] instead of the one derived from the latency budget (sandbox only).
    """

    dataset: str
    episode_ids: tuple[str, ...]
    model: ModelSpec
    rules: str
    mode: str
    latency_budget_s: float | None = None
    agents: str = AgentMode.LOG
    sandbox: bool = True
    query_timeout_s: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"EvalItem.mode must be one of {', '.join(MODES)}")
        if self.agents not in AGENT_MODES:
            raise ValueError(f"EvalItem.agents must be one of {', '.join(AGENT_MODES)}")
        if not self.episode_ids:
            raise ValueError("EvalItem has no episodes")


@dataclass(frozen=True)
class ItemError:
    """An episode the harness could not evaluate (bad input), with a one-line message."""

    episode_id: str
    message: str


def _run_group(episodes, model, rules, item: EvalItem) -> list[EpisodeResult]:
    if item.mode == EvalMode.CLOSED_LOOP:
        return run_closed_loop(episodes, model, rules, item.latency_budget_s, agents=item.agents)
    return run_open_loop(episodes, model, rules, item.latency_budget_s)


_HANDOVER: dict[int, tuple[tuple, Any]] = {}
"""pid -> (spec, budget, query timeout) and the driver's identity child (a SandboxedModel), waiting
for the first work item run in the same process (``--workers 1``): that item uses it instead of
building the model in a second child. Matched by equality (model kwargs may be lists)."""


def _budget(budget_s: float | None, rules) -> float:
    """The latency budget in force [s]: ``budget_s`` when given, else the rules'."""
    return latency_budget_s(rules) if budget_s is None else float(budget_s)


def _hand_over(model: Any, spec: ModelSpec, budget_s: float, query_timeout_s: float | None) -> None:
    _HANDOVER[os.getpid()] = ((spec, budget_s, query_timeout_s), model)


def _take_over(spec: ModelSpec, budget_s: float, query_timeout_s: float | None) -> Any:
    """The handed-over SandboxedModel of this process when it is for the same model and limits, else None."""
    key, model = _HANDOVER.pop(os.getpid(), ((), None))
    return model if key == (spec, budget_s, query_timeout_s) else None


def _sandboxed(spec: ModelSpec, budget_s: float, query_timeout_s: float | None):
    """A SandboxedModel (its child starts at once): the driver's handed-over one when it matches."""
    spare = _take_over(spec, budget_s, query_timeout_s)
    return spare if spare is not None else SandboxedModel(spec, budget_s, query_timeout_s)


def _model(item: EvalItem, rules):
    """A fresh model for the item as a context manager: in a sandbox child (started at once) or in-process."""
    if item.sandbox:
        return _sandboxed(item.model, _budget(item.latency_budget_s, rules), item.query_timeout_s)
    return contextlib.nullcontext(item.model.build())


def evaluate_item(item: EvalItem) -> list[EpisodeResult | ItemError]:
    """Evaluate one work item (runs in a worker process). Bad episodes come back as ItemError."""
    rules = load_rules(item.rules)
    # the sandbox child starts first: its interpreter start and model build overlap the loading below
    first = _model(item, rules) if item.sandbox else None
    try:
        ds = mdnex.open_dataset(item.dataset)
        episodes, errors = [], []
        for eid in item.episode_ids:
            try:
                ep = ds.episode(eid)
                verify_episode(ds, ep.meta)  # integrity at use: a tampered or bit-flipped episode is not scored
                episodes.append(ep)
            except MdnexError as e:
                errors.append(ItemError(eid, str(e)))
        if not episodes:
            return errors
        try:
            with (first if first is not None else _model(item, rules)) as model:
                return errors + _run_group(episodes, model, rules, item)
        except Exception as e:  # plugin faults are contained inside; this is bad input or a harness fault
            if len(episodes) == 1:
                return errors + [ItemError(episodes[0].episode_id, _message(e))]
    finally:
        if first is not None:
            first.close()
    out: list = list(errors)
    for ep in episodes:  # isolate the episode that broke the group
        try:
            with _model(item, rules) as model:
                out += _run_group([ep], model, rules, item)
        except Exception as e:
            out.append(ItemError(ep.episode_id, _message(e)))
    return out


def _message(e: BaseException) -> str:
    return " ".join((str(e) if isinstance(e, MdnexError) else f"{type(e).__name__}: {e}").split())


def _items(dataset: str, ids: list[str], model: ModelSpec, config: EvalConfig) -> list[EvalItem]:
    c, n = config, config.batch_size
    return [EvalItem(dataset, tuple(ids[k:k + n]), model, c.rules, c.mode, c.latency_budget_s, c.agents, c.sandbox,
                     c.query_timeout_s)
            for k in range(0, len(ids), n)]


def _progress(total: int, initial: int, quiet: bool):
    return tqdm(total=total, initial=initial, desc="evaluate", unit="ep", disable=quiet, leave=False)


def evaluate(dataset: str | Path, model: str | ModelSpec, out: str | Path,
             config: EvalConfig = EvalConfig()) -> dict:
    """Evaluate ``model`` (a name, ``module:Class``, ``file.py:Class``, or a :class:`~mdnex.plugin.ModelSpec`
    with a checkpoint and constructor kwargs) on a dataset split as ``config`` says and write
    ``out/summary.json``; returns the summary.

    ``config.latency_budget_s`` overrides the rules' per-query budget (0 = none); the value in force
    is part of the run's identity and of the summary, so results under another budget are
    never mixed. ``agents``: ``log`` (agents replay their logs) or ``reactive`` (vehicles follow
    their logged paths with IDM speeds, :mod:`mdnex.sim.reactive`); part of the run's identity. The
    summary records the model's benchmark track (``track``: ``sensor``, ``perception-given`` or
    ``privileged``, :func:`mdnex.sim.contract.track_of`). ``sandbox`` runs the plugin in a child
    process per work item (and for the identity read here), ``query_timeout_s`` [s] is its hard
    limit per call (:mod:`mdnex.eval.sandbox`); neither is part of the run's identity, since
    results with and without the sandbox are the same results. A checkpoint trained on episodes
    to evaluate (same episode or log, :func:`mdnex.io.training_lineage.train_overlap`) is refused
    unless ``allow_train_overlap``; the summary counts them (``train_overlap_episodes``)."""
    c = config
    split, mode, agents, rules, sandbox = c.split, c.mode, c.agents, c.rules, c.sandbox
    workers, executor, query_timeout_s, latency_budget_s = c.workers, c.executor, c.query_timeout_s, c.latency_budget_s
    t_start = time.time()
    try:
        rules_obj = load_rules(rules)
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise MdnexError(f"rules {rules}", f"cannot load the rules ({type(e).__name__}: {e})") from None

    budget = _budget(latency_budget_s, rules_obj)
    spec = model if isinstance(model, ModelSpec) else ModelSpec(model)
    # the sandbox child builds the model while the dataset opens; it gives the identity, then serves
    # the first work item when that runs in this process
    loaded: Any = _sandboxed(spec, budget, query_timeout_s) if sandbox else None
    try:
        ds = mdnex.open_dataset(dataset)
        ids = select_episode_ids(ds, split)
        if c.limit is not None:
            ids = ids[: c.limit]
        if mode == EvalMode.CLOSED_LOOP:
            _refuse_mapless(ds, ids)
        if loaded is None:
            loaded = spec.build()
        identity = loaded.identity()  # fail fast, and the model's identity for the records
        overlap = train_overlap(loaded.training_lineage(), ds, ids)
        if overlap and not c.allow_train_overlap:
            raise MdnexError(f"model {identity['name']}", f"was trained on {len(overlap)} of the {len(ids)} episodes "
                             f"to evaluate (e.g. {overlap[0]}: same episode or log); evaluate another split or "
                             "pass --allow-train-overlap")
        run_id = _json_normal({"mode": mode, "model": identity["spec"], "model_name": identity["name"],
                               "config_hash": identity["config_hash"], "rules_version": rules_obj.version,
                               "rules_hash": rules_obj.hash, "dataset_fingerprint": ds.fingerprint,
                               "latency_budget_s": budget, "agents": agents})
        out = Path(out)
        check_run(out, run_id)

        done: dict[str, EpisodeResult] = {}
        for eid in ids:
            r = read_result(out, eid, run_id)
            if r is not None:
                done[eid] = r
        todo = [e for e in ids if e not in done]
        errors: dict[str, str] = {}
        if sandbox and workers == 1 and executor == "local":
            _hand_over(loaded, spec, budget, query_timeout_s)
        elif sandbox:
            loaded.close()  # before a pool starts: its workers must not inherit the socket
        bar = _progress(len(ids), len(done), c.quiet)
        try:
            items = _items(str(Path(dataset).resolve()), todo, spec, c)
            for item, result in run_items(evaluate_item, items, workers=workers, executor=executor,
                                          address=c.address):
                if isinstance(result, BaseException):
                    msg = str(result) if isinstance(result, MdnexError) else f"{type(result).__name__}: {result}"
                    for eid in item.episode_ids:
                        errors[eid] = " ".join(msg.split())
                    bar.update(len(item.episode_ids))
                    continue
                for r in result:
                    if isinstance(r, ItemError):
                        errors[r.episode_id] = r.message
                    else:
                        write_result(out, r, run_id)
                        done[r.episode_id] = r
                bar.update(len(item.episode_ids))
        finally:
            bar.close()
    finally:
        if sandbox:  # unless a work item took it over (and closed it), the child ends here
            _HANDOVER.pop(os.getpid(), None)
            loaded.close()
    results = [done[e] for e in ids if e in done]
    summary = build_summary(results, rules_obj, ds, identity, mode=mode, split=split,
                            errors=errors, wall_s=time.time() - t_start, workers=workers, executor=executor,
                            batch_size=c.batch_size)
    summary = dataclasses.replace(
        summary, latency={**summary.latency, "budget_s": budget, "budget_from_rules": latency_budget_s is None,
                          "query_timeout_s": query_timeout_s},
        sandbox=bool(sandbox), train_overlap_episodes=len(overlap), agents=agents,
        camera_source=camera_source_counts(results),
        # vehicles of --agents reactive without a path: they replayed their logs (docs/benchmark.md)
        reactive_replayed_agents=sum(int((r.outcome.get("replayed_agents") if isinstance(r.outcome, dict)
                                          else getattr(r.outcome, "replayed_agents", 0)) or 0) for r in results),
        track=track_of(loaded.inputs, loaded.privileged), localisation=localisation_of(loaded.inputs))
    write_summary(out, summary)
    write_episodes_table(out, results)
    if mode == EvalMode.OPEN_LOOP:
        write_predictions(out / PREDICTIONS_FILE, results, ds.fingerprint)
    if errors:
        write_json_atomic(out / "errors.json", dict(sorted(errors.items())))
    elif (out / "errors.json").exists():
        (out / "errors.json").unlink()
    return summary.to_dict()


def _refuse_mapless(ds, ids: list[str]) -> None:
    """Closed loop needs a map (BEV crops, route, off-road): refuse episodes whose lineage says ``has_map``
    false (BDD-X clips) with one line."""
    df = ds.episodes
    rows = df[df["episode_id"].isin(set(ids))]
    bad = [e for e, lj in zip(rows["episode_id"], rows["lineage_json"])
           if lj and json.loads(lj).get("has_map", True) is False]
    if bad:
        raise MdnexError(ds.root, f"{len(bad)} of the {len(ids)} episodes to evaluate have no map (has_map false, "
                                  f"e.g. {sorted(bad)[0]}): closed-loop evaluation needs one; use --mode open-loop "
                                  "or a subset without them (e.g. --exclude-sources bddx)")


def _json_normal(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def camera_source_counts(results: Iterable[EpisodeResult]) -> dict:
    """Episodes per camera source: ``logged`` images or ``rendered`` at the simulated state (synthetic
    episodes in closed loop; open loop and results from before rendered cameras count as logged)."""
    counts = dict.fromkeys(CAMERA_SOURCES, 0)
    for r in results:
        src = getattr(r.outcome, "camera_source", None) or "logged"
        counts[src if src in counts else "logged"] += 1
    return counts


def write_predictions(path: Path, results: Iterable[EpisodeResult], dataset_fingerprint: str) -> None:
    """The open-loop answers of every fault-free episode in the submission schema, bound to the dataset."""
    parts = [r.steps.assign(episode_id=r.episode_id) for r in results if r.status == ResultStatus.OK and len(r.steps)]
    if not parts:
        return
    df = pd.concat(parts, ignore_index=True)
    df = df.rename(columns={"steer_rad": "steering"})[["episode_id", "frame_index", "steering", "speed_norm",
                                                        "explanation"]]
    with AtomicFile(path, path.with_name(TMP_PREFIX + path.name)) as tmp:
        write_submission(tmp, df, dataset_fingerprint)
