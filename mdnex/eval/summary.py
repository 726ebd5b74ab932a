"""``summary.json`` of an evaluation (:class:`RunSummary`): the metric aggregates plus full provenance."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import platform
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import mdnex
from mdnex.errors import MdnexError
from mdnex.eval.config import MODES, EvalMode
from mdnex.eval.explain import explanation_scores
from mdnex.eval.openloop import open_loop_summary
from mdnex.eval.results import SCHEMA_VERSION, SUMMARY_FILE, EpisodeResult, ResultStatus, read_json, schema_version
from mdnex.io.atomic import write_json_atomic
from mdnex.io.jsonsafe import json_safe
from mdnex.metrics.aggregate import summarize
from mdnex.sim.contract import TRACKS


@dataclass(frozen=True)
class RunSummary:
    """What ``summary.json`` holds: the run's identity and provenance as fields, and ``metrics``,
    the aggregates by the metric core's names (closed loop: :func:`mdnex.metrics.summarize`'s
    ``sr``, ``sr_ci95``, ``spl``, ``collision_rate``, ``infractions`` (episode rates), ``by_source``, ...;
    open loop: ``episodes_scored``, ``open_loop``), which the file holds beside the fields, at its top level.

    ``model`` is the model's identity (``name``, ``config_hash``, ``privileged``, ``inputs``; a bare name
    in hand-made results). Fields after ``metrics`` are None in results written before they existed
    or by hand.
    """

    rules_version: str
    rules_hash: str
    dataset_fingerprint: str
    model: dict | str
    mode: str = EvalMode.CLOSED_LOOP
    episodes: int | None = None
    metrics: Mapping[str, Any] = field(default_factory=dict)
    split: str | None = None
    model_id: str | None = None
    config_hash: str | None = None
    privileged: bool | None = None          # copy of model["privileged"]
    track: str | None = None                # mdnex.sim.contract.Track
    localisation: str | None = None
    agents: str | None = None               # mdnex.sim.reactive.AgentMode
    episodes_ok: int | None = None          # results without a plugin fault
    plugin_faults: dict | None = None       # {"episodes": n, "reasons": {episode_id: reason}}
    not_evaluated: dict | None = None       # {"episodes": n, "errors": {episode_id: error}}
    latency: dict | None = None             # per-query latency statistics [s] and the budget in force
    explanations: dict | None = None
    camera_source: dict | None = None       # {logged|rendered: episodes}
    reactive_replayed_agents: int | None = None
    train_overlap_episodes: int | None = None
    sandbox: bool | None = None
    package_version: str | None = None
    hardware: dict | None = None
    run: dict | None = None                 # workers, executor, batch_size, wall_s, finished_utc
    open_loop_results: str | None = None    # folder of the open-loop run merged into this row (leaderboard)
    schema_version: int = SCHEMA_VERSION    # of the file it was read from; to_dict writes the current one

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not isinstance(self.model, (dict, str)):
            raise ValueError(f"model must be an identity object or a name, got {self.model!r}")
        flag = self.model.get("privileged") if isinstance(self.model, dict) else None
        for name, v in (("model.privileged", flag), ("privileged", self.privileged)):
            if v is not None and not isinstance(v, bool):
                raise ValueError(f"{name} must be true or false, got {v!r}")
        if self.track is not None and self.track not in TRACKS:
            raise ValueError(f"track must be one of {', '.join(TRACKS)}, got {self.track!r}")
        clash = sorted(set(self.metrics) & _FIELDS)
        if clash:
            raise ValueError(f"metrics must not reuse summary field names {clash}")

    def to_dict(self) -> dict:
        """The ``summary.json`` object: the fields, then the metrics, at one level."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "metrics"}
        return json_safe({**out, "schema_version": SCHEMA_VERSION, **self.metrics})

    @classmethod
    def from_dict(cls, data: dict, where: str | Path) -> RunSummary:
        """Inverse of :meth:`to_dict` for every supported schema version: the top-level keys named
        like a field fill it, every other key is a metric. A bad summary is an MdnexError naming ``where``."""
        version = schema_version(data, where)
        missing = [k for k in _REQUIRED if k not in data]
        if missing:
            raise MdnexError(where, f"missing keys {missing}")
        known = {k: v for k, v in data.items() if k in _FIELDS and k != "schema_version"}
        try:
            return cls(**known, metrics={k: v for k, v in data.items() if k not in _FIELDS},
                       schema_version=version)
        except (TypeError, ValueError) as e:
            raise MdnexError(where, str(e)) from None


_FIELDS = frozenset(f.name for f in dataclasses.fields(RunSummary)) - {"metrics"}
_REQUIRED = tuple(f.name for f in dataclasses.fields(RunSummary)
                  if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)


def read_summary(folder: str | Path) -> RunSummary:
    """``folder/summary.json``; absent, unreadable, bad or of an unsupported version: MdnexError."""
    p = Path(folder) / SUMMARY_FILE
    if not p.is_file():
        raise MdnexError(folder, f"not an evaluation folder (no {SUMMARY_FILE})")
    return RunSummary.from_dict(read_json(p), p)


def write_summary(folder: str | Path, summary: RunSummary) -> None:
    write_json_atomic(Path(folder) / SUMMARY_FILE, summary.to_dict())


def hardware() -> dict:
    """Where the run happened: CPU model and count, memory, OS, Python, accelerator if torch is loaded."""
    info: dict[str, Any] = {"machine": platform.machine(), "system": platform.system(),
                            "release": platform.release(), "python": platform.python_version(),
                            "cpu_count": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        info["cpu"] = platform.processor() or None
    try:
        info["memory_gb"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    torch = sys.modules.get("torch")
    if torch is not None:
        info["torch"] = torch.__version__
        try:
            info["accelerator"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
        except Exception:  # a broken CUDA setup must not break the record
            info["accelerator"] = None
    return info


def _explanation_stats(results: Sequence[EpisodeResult]) -> dict:
    n = sum(len(r.steps) for r in results)
    with_text = sum(int(r.steps["explanation"].notna().sum()) for r in results if len(r.steps))
    return {"queries": int(n), "with_explanation": int(with_text)}


def latency_stats(results: Iterable[EpisodeResult]) -> dict:
    """Per-query latency [s] over all steps (call time / batch size): mean, p50, p95, max, queries."""
    lat = [r.steps["latency_s"].to_numpy(float) for r in results if len(r.steps)]
    if not lat:
        return {"queries": 0}
    a = np.concatenate(lat)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"queries": 0}
    return {"queries": int(a.size), "mean_s": float(a.mean()), "p50_s": float(np.percentile(a, 50)),
            "p95_s": float(np.percentile(a, 95)), "max_s": float(a.max())}


def build_summary(results: Sequence[EpisodeResult], rules, ds, model_identity: dict, *, mode: str,
                  split: str | None, errors: dict[str, str], wall_s: float, workers: int, executor: str,
                  batch_size: int) -> RunSummary:
    """Aggregate the per-episode results (closed loop: SR/SPL/CR through ``mdnex.metrics.summarize``)."""
    if mode == EvalMode.CLOSED_LOOP:
        outcomes = [r.outcome for r in results]
        metrics = summarize(outcomes, rules, ds.fingerprint, model_identity) if outcomes else {"episodes": 0}
    else:
        metrics = open_loop_summary(results, rules, ds)
    failed = {r.episode_id: r.reason for r in results if r.status == ResultStatus.FAILED}
    return RunSummary(
        rules_version=rules.version, rules_hash=rules.hash, dataset_fingerprint=ds.fingerprint,
        model=model_identity, mode=mode, episodes=int(metrics["episodes"]),
        # the metric core repeats the run's identity; the summary's fields hold it
        metrics={k: v for k, v in json_safe(metrics).items() if k not in _FIELDS},
        split=split, model_id=model_identity.get("name"), config_hash=model_identity.get("config_hash"),
        privileged=bool(model_identity.get("privileged")),
        episodes_ok=sum(r.status == ResultStatus.OK for r in results),
        plugin_faults={"episodes": len(failed), "reasons": dict(sorted(failed.items()))},
        not_evaluated={"episodes": len(errors), "errors": dict(sorted(errors.items()))},
        latency=latency_stats(results),
        explanations={**_explanation_stats(results), **explanation_scores(results, ds, rules, mode)},
        package_version=mdnex.__version__,
        hardware=hardware(),
        run={"workers": int(workers), "executor": executor, "batch_size": int(batch_size),
             "wall_s": round(float(wall_s), 3),
             "finished_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")},
    )
