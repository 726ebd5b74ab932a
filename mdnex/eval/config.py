"""What an evaluation runs beyond the dataset, the model and the output folder: :class:`EvalConfig`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from mdnex.constants import Split
from mdnex.errors import MdnexError
from mdnex.metrics.rules import DEFAULT_RULES
from mdnex.parallel import EXECUTORS
from mdnex.sim.reactive import AGENT_MODES, AgentMode


class EvalMode(StrEnum):
    """Evaluation modes: the model drives the simulator, or it answers on the logged observations."""

    CLOSED_LOOP = "closed-loop"
    OPEN_LOOP = "open-loop"


MODES = tuple(m.value for m in EvalMode)
"""The values of :class:`EvalMode`, in order (``click.Choice`` matches an Enum choice by its name)."""


@dataclass(frozen=True)
class EvalConfig:
    """How :func:`mdnex.eval.runner.evaluate` runs. Invalid values raise :class:`MdnexError` naming the
    ``mdnex evaluate`` option, so library and command-line users read the same one line.

    ``split``: the split to evaluate (``None`` or ``"all"``: every episode); ``limit``: only the first
    N episodes (sorted ids); ``batch_size``: episodes stepped together per work item;
    ``latency_budget_s``: per-query budget [s] instead of the rules' (0 = none); ``agents``: ``log``
    or ``reactive`` (:mod:`mdnex.sim.reactive`); ``sandbox``: run the plugin in a child process,
    whose hard limit per call is ``query_timeout_s`` [s]; ``allow_train_overlap``: score a checkpoint
    on episodes it was trained on; ``address``: the Ray cluster (``executor="ray"``).
    """

    split: str | None = Split.TEST.value  # reaches messages as repr
    mode: str = EvalMode.CLOSED_LOOP
    agents: str = AgentMode.LOG
    rules: str = DEFAULT_RULES
    batch_size: int = 16
    limit: int | None = None
    workers: int = 1
    executor: str = "local"
    address: str | None = None
    latency_budget_s: float | None = None
    sandbox: bool = True
    query_timeout_s: float | None = None
    allow_train_overlap: bool = False
    quiet: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise MdnexError("--mode", f"unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.agents not in AGENT_MODES:
            raise MdnexError("--agents", f"unknown agent mode {self.agents!r}; choose one of {', '.join(AGENT_MODES)}")
        if self.executor not in EXECUTORS:
            raise MdnexError("--executor", f"unknown executor {self.executor!r}; choose one of {', '.join(EXECUTORS)}")
        for name, value in (("--batch-size", self.batch_size), ("--workers", self.workers),
                            ("--limit", 1 if self.limit is None else self.limit)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise MdnexError(name, f"must be an integer >= 1, got {value!r}")
        if self.latency_budget_s is not None and not _finite(self.latency_budget_s, 0.0, closed=True):
            raise MdnexError("--latency-budget", f"must be a number >= 0, got {self.latency_budget_s}")
        if self.query_timeout_s is not None and not _finite(self.query_timeout_s, 0.0, closed=False):
            raise MdnexError("--query-timeout", f"must be a number > 0, got {self.query_timeout_s}")
        if not self.rules:
            raise MdnexError("--rules", "is empty")


def _finite(value: object, low: float, closed: bool) -> bool:
    """``value`` is a finite number above ``low`` (or equal to it when ``closed``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    return value >= low if closed else value > low
