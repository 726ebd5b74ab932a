"""Fault containment around a model plugin: every reset/act call is checked and timed.

A fault (an exception, a return value of the wrong type or length, NaN/inf, a speed
outside [0, 1], a steering angle beyond the sanity bound, or a query slower than the
rules' latency budget) fails only the episodes it concerns, with a one-line reason;
the others continue. The budget applies to the time per episode of a batched query
(call time / batch size), one measurement for the whole call: an overrun fails every
episode of that call. The run's very first query is exempt (lazy initialisation), and with
a sandbox the first query of every fresh plugin process.
When a batched call raises, it is retried one episode at a time
so a fault in one episode does not take its batch mates down.

The plugin runs in-process or in a sandbox child (:class:`mdnex.eval.sandbox.SandboxedPlugin`):
the checks are the same and stay here, in the parent. A sandbox adds its own faults, the
plugin process's death and a call past the hard limit; the latter is a latency fault of the
whole call (every episode of it fails, no retry: a hang would cost the limit once per episode),
the former is retried like an exception.
With a sandbox, a query's time is the exchange with the child (the IPC included), without a
restart before it.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from mdnex.eval.sandbox import SandboxedPlugin, SandboxFault, SandboxTimeout
from mdnex.plugin import EpisodeInfo
from mdnex.sim.observation import Actions, Observations

if TYPE_CHECKING:
    from mdnex.metrics.rules import Rules

PLUGIN_FAULTS = (Exception, SystemExit)
"""What a plugin call may raise without ending the run: any exception, and ``sys.exit()`` (a
plugin's exit is its own fault, never the harness's exit code). In-process a ``KeyboardInterrupt``
ends the run (the user's Ctrl-C); in a sandbox the child reports it as a fault."""

STEER_SANITY_RAD = np.pi / 2
"""A front-wheel angle beyond this is a broken output, not a command to clip (the default bound of
a :class:`ModelGuard`; evaluations use the rules' ``actions.steer_valid_abs_rad``, also pi/2)."""


def latency_budget_s(rules: Rules) -> float:
    """The per-query latency budget [s] from the rules (``actions.latency_budget_s``; 0 = none)."""
    return rules.actions.latency_budget_s


def steer_valid_abs_rad(rules: Rules) -> float:
    """|steer| beyond this is a broken output (``actions.steer_valid_abs_rad``); below it the rollout clips."""
    return rules.actions.steer_valid_abs_rad


def range_tolerance(rules: Rules) -> float:
    """Slack on the speed range and the steering bound (``actions.range_tolerance``)."""
    return rules.actions.range_tolerance


def fault_reason(e: BaseException) -> str:
    """The one-line reason of a plugin fault: a sandbox's as it is, else the exception and where it was raised."""
    if isinstance(e, SandboxFault):
        return str(e)
    msg = " ".join(str(e).split())
    frame = traceback.extract_tb(e.__traceback__)[-1] if e.__traceback__ else None
    where = f" at {frame.filename.rsplit('/', 1)[-1]}:{frame.lineno}" if frame else ""
    return (f"plugin raised {type(e).__name__}" + (f": {msg}" if msg else "") + where)[:300]


@dataclass(frozen=True)
class StepResult:
    """The checked answer for B episodes: actions (rows of failed episodes are zero), failures, timing."""

    steer_rad: np.ndarray
    speed_norm: np.ndarray
    explanation: tuple[str | None, ...]
    confidence: np.ndarray
    failures: dict[int, str]
    latency_s: float
    per_episode_latency_s: float


def subset(obs: Observations, rows: Sequence[int]) -> Observations:
    """The observations of the given rows (same fields, B' = len(rows))."""
    idx = np.asarray(rows, dtype=np.int64)
    kw = {}
    for f in fields(obs):  # every per-episode field, so a new input can never be left unsliced
        v = getattr(obs, f.name)
        if isinstance(v, np.ndarray):
            kw[f.name] = v[idx]
        elif isinstance(v, tuple):
            kw[f.name] = tuple(v[i] for i in idx)
    return replace(obs, **kw)


class ModelGuard:
    """Calls a plugin with checks; never lets a plugin fault escape."""

    def __init__(self, plugin: Any, budget_s: float, steer_bound_rad: float = STEER_SANITY_RAD,
                 tolerance: float = 1e-6):
        self.plugin = plugin
        self.budget_s = float(budget_s)
        self.steer_bound_rad = float(steer_bound_rad)
        self.tol = float(tolerance)
        self._warmed_up = False  # the first query (lazy init, JIT) is not held to the budget
        self._sandbox = plugin if isinstance(plugin, SandboxedPlugin) else None

    def running(self, episode_ids: Sequence[str]) -> None:
        """The episodes still running: a restarted sandbox re-sends their reset infos (in-process: nothing)."""
        if self._sandbox is not None:
            self._sandbox.running(episode_ids)

    def reset(self, infos: Sequence[EpisodeInfo]) -> dict[int, str]:
        """Batched reset; returns {row: reason} for episodes whose reset failed."""
        try:
            self.plugin.reset(list(infos))
            return {}
        except SandboxTimeout as e:  # a hang is not retried per episode (the hard limit each)
            return {i: "reset: " + fault_reason(e) for i in range(len(infos))}
        except PLUGIN_FAULTS:
            pass
        failures = {}
        for i, info in enumerate(infos):
            try:
                self.plugin.reset([info])
            except PLUGIN_FAULTS as e:
                failures[i] = "reset: " + fault_reason(e)
        return failures

    def act(self, obs: Observations) -> StepResult:
        n = len(obs)
        out, err, elapsed, fresh = self._call(obs)
        wrong_length = isinstance(out, Actions) and len(out.steer_rad) != n
        # find the faulty queries; the others stand. A hard timeout is the latency of the whole call
        retry = (err is not None and not isinstance(err, SandboxTimeout)) or wrong_length
        if retry and n > 1:
            return self._act_singly(obs)
        if err is not None:
            return self._failed_all(n, fault_reason(err), elapsed)
        return self._check(out, n, elapsed, fresh)

    def _call(self, obs: Observations) -> tuple[Any, BaseException | None, float, bool]:
        """(answer, fault, call time [s], first query of a fresh plugin process) of one act call."""
        fresh = self._sandbox is not None and self._sandbox.cold
        t0 = time.perf_counter()
        try:
            out, err = self.plugin.act(obs), None
        except PLUGIN_FAULTS as e:
            out, err = None, e
        elapsed = self._sandbox.last_call_s if self._sandbox is not None else time.perf_counter() - t0
        return out, err, elapsed, fresh

    def _failed_all(self, n: int, reason: str, elapsed: float) -> StepResult:
        return StepResult(np.zeros(n), np.zeros(n), (None,) * n, np.full(n, np.nan),
                          {i: reason for i in range(n)}, elapsed, elapsed / max(n, 1))

    def _check(self, out: Any, n: int, elapsed: float, fresh: bool = False) -> StepResult:
        if not isinstance(out, Actions):
            return self._failed_all(n, f"act() returned {type(out).__name__}, not Actions", elapsed)
        if len(out.steer_rad) != n:
            return self._failed_all(n, f"act() returned {len(out.steer_rad)} actions for {n} episodes", elapsed)
        per_ep = elapsed / max(n, 1)
        failures: dict[int, str] = {}
        warm, self._warmed_up = self._warmed_up and not fresh, True
        if warm and self.budget_s > 0 and per_ep > self.budget_s:
            reason = f"query latency {per_ep:.3f} s per episode over the budget of {self.budget_s:g} s"
            failures = {i: reason for i in range(n)}
        steer = np.asarray(out.steer_rad, dtype=np.float64).copy()
        speed = np.asarray(out.speed_norm, dtype=np.float64).copy()
        for i in np.nonzero(~np.isfinite(steer) | ~np.isfinite(speed))[0]:
            failures.setdefault(int(i), f"non-finite action (steer_rad={steer[i]!r}, speed_norm={speed[i]!r})")
        with np.errstate(invalid="ignore"):
            bad_speed = np.isfinite(speed) & ((speed < -self.tol) | (speed > 1.0 + self.tol))
            bad_steer = np.isfinite(steer) & (np.abs(steer) > self.steer_bound_rad + self.tol)
        for i in np.nonzero(bad_speed)[0]:
            failures.setdefault(int(i), f"speed_norm {speed[i]:.4g} outside [0, 1]")
        for i in np.nonzero(bad_steer)[0]:
            failures.setdefault(int(i), f"steer_rad {steer[i]:.4g} beyond +-{self.steer_bound_rad:.3g} rad")
        expl = _explanations(out.explanation, n)
        if isinstance(expl, str):
            return self._failed_all(n, expl, elapsed)
        conf = np.full(n, np.nan) if out.confidence is None else np.asarray(out.confidence, dtype=np.float64)
        if conf.shape != (n,):
            return self._failed_all(n, f"act() returned {conf.size} confidences for {n} episodes", elapsed)
        rows = list(failures)
        steer[rows] = 0.0
        speed[rows] = 0.0
        speed = np.clip(speed, 0.0, 1.0)  # within the tolerance
        return StepResult(steer, speed, expl, conf, failures, elapsed, per_ep)

    def _act_singly(self, obs: Observations) -> StepResult:
        n = len(obs)
        steer, speed, conf = np.zeros(n), np.zeros(n), np.full(n, np.nan)
        expl: list[str | None] = [None] * n
        failures: dict[int, str] = {}
        total = 0.0
        for i in range(n):
            out, err, dt, fresh = self._call(subset(obs, [i]))
            total += dt
            if err is not None:
                failures[i] = fault_reason(err)
                continue
            r = self._check(out, 1, dt, fresh)
            if r.failures:
                failures[i] = r.failures[0]
                continue
            steer[i], speed[i], conf[i], expl[i] = r.steer_rad[0], r.speed_norm[0], r.confidence[0], r.explanation[0]
        return StepResult(steer, speed, tuple(expl), conf, failures, total, total / max(n, 1))


def _explanations(expl: Any, n: int) -> tuple[str | None, ...] | str:
    if expl is None:
        return (None,) * n
    try:
        items = list(expl)
    except TypeError:
        return f"act() returned explanation of type {type(expl).__name__}"
    if len(items) != n:
        return f"act() returned {len(items)} explanations for {n} episodes"
    out = []
    for e in items:
        if e is not None and not isinstance(e, str):
            return f"act() returned a non-string explanation ({type(e).__name__})"
        out.append(e)
    return tuple(out)


def guard_for(plugin: Any, rules: Rules, budget_s: float | None = None) -> ModelGuard:
    """A guard with the rules' latency budget (or ``budget_s``; 0 = none), steering bound and range tolerance."""
    budget = latency_budget_s(rules) if budget_s is None else float(budget_s)
    return ModelGuard(plugin, budget, steer_valid_abs_rad(rules), range_tolerance(rules))
