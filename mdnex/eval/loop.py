"""The batched query loops: closed loop through the simulator, open loop over the logged frames.

Both step all episodes of a work item together: one ``act`` call per step for every
episode still running, so a batched model amortises its cost over the batch. The model is a
``LoadedModel`` (plugin in-process) or a ``SandboxedModel`` (plugin in a child process,
:mod:`mdnex.eval.sandbox`); the loops tell its guard which episodes still run, for restarts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.eval.config import EvalMode
from mdnex.eval.episodes import load_logged, logged_observations
from mdnex.eval.guard import guard_for
from mdnex.eval.openloop import episode_metrics
from mdnex.eval.results import STEPS_SCHEMA, EpisodeResult, ResultStatus
from mdnex.metrics.openloop import pool_open_loop
from mdnex.metrics.rollout import BatchRollout
from mdnex.plugin import LoadedModel
from mdnex.sim.contract import episode_info, expert_labels, restrict, visible_inputs
from mdnex.sim.observation import EGO_FIELDS, Actions, Observations
from mdnex.sim.reactive import AgentMode

if TYPE_CHECKING:
    from mdnex.eval.sandbox import SandboxedModel

_SPEED = EGO_FIELDS.index("speed_mps")


class _StepLog:
    """Per-episode rows of the steps table, appended as the loop runs."""

    def __init__(self, episode_ids: Sequence[str], labels):
        self.rows: dict[str, list[dict]] = {e: [] for e in episode_ids}
        self.labels = labels

    def add(self, obs: Observations, res, speed_mps: np.ndarray | None = None) -> None:
        """Record one query step of the unrestricted observations ``obs`` (the pose is always there);
        ``speed_mps`` (B,) is the ego speed (else taken from ``obs.ego``)."""
        n = len(obs)
        if speed_mps is not None:
            speed = np.asarray(speed_mps, dtype=np.float64)
        else:
            speed = obs.ego[:, _SPEED].astype(np.float64) if obs.ego is not None else np.full(n, np.nan)
        for r, eid in enumerate(obs.episode_ids):
            lab = self.labels.get(eid)
            es, ev = lab.at(int(obs.frame_index[r])) if lab is not None else (np.nan, np.nan)
            rows = self.rows[eid]
            rows.append({
                "step": len(rows), "frame_index": int(obs.frame_index[r]),
                "x_m": float(obs.pose[r, 0]), "y_m": float(obs.pose[r, 1]), "yaw_rad": float(obs.pose[r, 2]),
                "speed_mps": float(speed[r]), "steer_rad": float(res.steer_rad[r]),
                "speed_norm": float(res.speed_norm[r]), "expert_steer_rad": float(es),
                "expert_speed_norm": float(ev), "explanation": res.explanation[r],
                "confidence": float(res.confidence[r]), "latency_s": float(res.per_episode_latency_s),
                "batch_size": n, "fault": res.failures.get(r),
            })

    def frame(self, eid: str) -> pd.DataFrame:
        return pd.DataFrame(self.rows[eid])


def _empty_steps() -> pd.DataFrame:
    return STEPS_SCHEMA.empty_table().to_pandas()


def run_closed_loop(episodes: Sequence, model: LoadedModel | SandboxedModel, rules,
                    latency_budget_s: float | None = None, agents: str = AgentMode.LOG) -> list[EpisodeResult]:
    """Roll out ``model`` on the episodes together; returns one result per episode, in order.

    ``latency_budget_s`` overrides the rules' per-query budget (0 = no budget); ``agents`` is the
    agent mode (``log`` or ``reactive``)."""
    ids = [ep.episode_id for ep in episodes]
    labels = {ep.episode_id: expert_labels(ep) for ep in episodes}
    shown = visible_inputs(model.inputs, rules)
    from mdnex.synth.render import EpisodeRenderer  # here: the synth town would load at every CLI start

    sim = BatchRollout(list(episodes), rules, shown, agents=agents, camera_renderer=EpisodeRenderer)
    infos = [episode_info(ep, rules, model.privileged, sc.nav_route, labels[ep.episode_id])
             for ep, sc in zip(episodes, sim.scenes)]
    guard = guard_for(model.plugin, rules, latency_budget_s)
    faults: dict[str, str] = {}
    for i, reason in guard.reset(infos).items():
        faults[ids[i]] = reason
        sim.fail_episode(i, reason)
    log = _StepLog(ids, labels)
    while not sim.done:
        rows = sim.query_rows()
        if len(rows) == 0:  # nobody due for a new action: controls are held
            sim.step(None, rows)
            continue
        full = sim.observations(rows)
        obs = restrict(full, shown)
        guard.running([ids[i] for i in np.nonzero(sim.active)[0]])
        res = guard.act(obs)
        log.add(full, res, sim.v[rows] if hasattr(sim, "v") else None)  # simulated speed
        for r, reason in res.failures.items():
            eid = obs.episode_ids[r]
            faults.setdefault(eid, reason)
            sim.fail_episode(int(rows[r]), reason)
        if sim.done:
            break
        keep = np.array([k for k in range(len(rows)) if k not in res.failures], dtype=np.int64)
        sim.step(Actions(steer_rad=res.steer_rad[keep], speed_norm=res.speed_norm[keep]), rows[keep])
    outcomes = sim.outcomes()
    out = []
    for eid, outcome, camera_source in zip(ids, outcomes, sim.camera_source):
        outcome = dataclasses.replace(outcome, camera_source=camera_source,  # rendered or logged camera frames
                                      replayed_agents=int(sim.reactive.replayed_vehicles[len(out)])
                                      if sim.reactive is not None else 0)
        steps = log.frame(eid) if log.rows[eid] else _empty_steps()
        reason = faults.get(eid)
        out.append(EpisodeResult(episode_id=eid, mode=EvalMode.CLOSED_LOOP, outcome=outcome, steps=steps,
                                 status=ResultStatus.FAILED if reason else ResultStatus.OK, reason=reason))
    return out


def run_open_loop(episodes: Sequence, model: LoadedModel | SandboxedModel, rules,
                  latency_budget_s: float | None = None) -> list[EpisodeResult]:
    """Query ``model`` at every logged frame (logged pose and inputs); returns one result per episode.

    Open loop keeps the logged observations, route and episode row under every rules version:
    it scores predictions of the logged actions, not driving."""
    ids = [ep.episode_id for ep in episodes]
    labels = {ep.episode_id: expert_labels(ep) for ep in episodes}
    infos = [episode_info(ep, rules, model.privileged, labels=labels[ep.episode_id]) for ep in episodes]
    shown = visible_inputs(model.inputs, rules)
    logs = [load_logged(ep, shown) for ep in episodes]
    guard = guard_for(model.plugin, rules, latency_budget_s)
    faults: dict[str, str] = {ids[i]: r for i, r in guard.reset(infos).items()}
    log = _StepLog(ids, labels)
    n_layers = len(C.BEV_LAYERS)
    for row in range(max(lg.n_frames for lg in logs)):
        live = [k for k, lg in enumerate(logs) if row < lg.n_frames and ids[k] not in faults]
        if not live:
            break
        full = logged_observations([logs[k] for k in live], [row] * len(live), shown, n_layers)
        obs = restrict(full, shown)
        guard.running([ids[k] for k in live])
        res = guard.act(obs)
        log.add(full, res, np.array([logs[k].speed[row] for k in live]))
        for r, reason in res.failures.items():
            faults.setdefault(obs.episode_ids[r], reason)

    out = []
    for ep, lg in zip(episodes, logs):
        eid = ep.episode_id
        steps = log.frame(eid) if log.rows[eid] else _empty_steps()
        reason = faults.get(eid)
        record = {"episode_id": eid, "n_frames": lg.n_frames, "queried": int(len(steps)),
                  "status": ResultStatus.FAILED if reason else ResultStatus.OK}
        if reason is None and len(steps):
            pred = steps.set_index("frame_index").reindex(np.arange(lg.n_frames))
            record["metrics"] = episode_metrics(ep, pred["steer_rad"].to_numpy(float),
                                                pred["speed_norm"].to_numpy(float), rules)
            record["means"] = pool_open_loop([record["metrics"]], rules)
        out.append(EpisodeResult(episode_id=eid, mode=EvalMode.OPEN_LOOP, outcome=record, steps=steps,
                                 status=ResultStatus.FAILED if reason else ResultStatus.OK, reason=reason))
    return out
