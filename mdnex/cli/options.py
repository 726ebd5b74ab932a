"""The options the ``mdnex`` commands share, built from the library's constants, and :func:`command_line`.

Each factory returns a click decorator; an option spelled the same in two commands is built here
once, so its type, range and choices never differ between them (the help may say what it means
for that command).
"""

from __future__ import annotations

import shlex
from collections.abc import Callable

import click

from mdnex.constants import Split
from mdnex.eval.config import MODES, EvalConfig
from mdnex.metrics.rules import DEFAULT_RULES
from mdnex.parallel import EXECUTORS
from mdnex.sim.reactive import AGENT_MODES

ARGV_KEY = "mdnex.argv"
"""``ctx.meta`` key of the arguments ``mdnex`` was started with (set by :class:`mdnex.cli.MdnexGroup`)."""
_DEFAULTS = EvalConfig()

Decorator = Callable[[Callable], Callable]


def command_line() -> str:
    """The running command as typed, shell-quoted (``mdnex convert waymo --input a.tfrecord ...``): the
    provenance every command records in what it writes."""
    ctx = click.get_current_context()
    argv = ctx.meta.get(ARGV_KEY)
    return shlex.join(["mdnex", *argv]) if argv is not None else ctx.command_path


def quiet_option(help: str = "No progress bars.") -> Decorator:
    return click.option("-q", "--quiet", is_flag=True, help=help)


def force_option(help: str = "Write into a non-empty folder mdnex did not make (never deletes).") -> Decorator:
    return click.option("--force", is_flag=True, help=help)


def json_option(help: str) -> Decorator:
    return click.option("--json", "as_json", is_flag=True, help=help)


def out_option(help: str, default: object = None, **path: object) -> Decorator:
    """``--out``, required unless it has a ``default``; ``path``: arguments of :class:`click.Path`."""
    if default is None:  # an explicit default of None would satisfy ``required``
        return click.option("--out", "out", required=True, type=click.Path(**path), help=help)
    return click.option("--out", "out", default=default, show_default=True, type=click.Path(**path), help=help)


def workers_option(help: str | None = None, max_workers: int | None = None) -> Decorator:
    return click.option("--workers", type=click.IntRange(min=1, max=max_workers), default=1, show_default=True,
                        help=help)


def jobs_option(help: str) -> Decorator:
    return click.option("--jobs", type=click.IntRange(min=1), default=2, show_default=True, help=help)


def executor_options(f: Callable) -> Callable:
    """``--executor`` (:data:`mdnex.parallel.EXECUTORS`) and ``--address`` (the Ray cluster)."""
    f = click.option("--address", default=None, help="Ray cluster address (with --executor ray).")(f)
    return click.option("--executor", type=click.Choice(EXECUTORS), default=EXECUTORS[0], show_default=True)(f)


def window_options(window_help: str, stride_help: str = "Window start spacing [s] (default: window length).") \
        -> Decorator:
    """``--window-s`` and ``--stride-s`` [s], both > 0 (the converters' episode windows)."""
    def deco(f: Callable) -> Callable:
        f = click.option("--stride-s", type=click.FloatRange(min=0, min_open=True), default=None,
                         help=stride_help)(f)
        return click.option("--window-s", type=click.FloatRange(min=0, min_open=True), default=None,
                            help=window_help)(f)
    return deco


def seed_option(help: str | None = None) -> Decorator:
    return click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help=help)


def split_option(default: str = Split.TEST.value,
                 help: str = "Split to evaluate ('all' for every episode).") -> Decorator:
    return click.option("--split", default=default, show_default=True, help=help)


def rules_option() -> Decorator:
    return click.option("--rules", default=DEFAULT_RULES, show_default=True,
                        help="Rules version or path to a rules YAML.")


def mode_option() -> Decorator:
    return click.option("--mode", type=click.Choice(MODES), default=_DEFAULTS.mode.value, show_default=True)


def agents_option(help: str = "Closed loop: agents replay their logs, or vehicles react (IDM along their "
                              "logged paths).") -> Decorator:
    return click.option("--agents", type=click.Choice(AGENT_MODES), default=_DEFAULTS.agents.value,
                        show_default=True, help=help)


def batch_size_option(default: int, help: str | None = None) -> Decorator:
    return click.option("--batch-size", type=click.IntRange(min=1), default=default, show_default=True, help=help)


def limit_option(help: str) -> Decorator:
    return click.option("--limit", type=click.IntRange(min=1), default=None, help=help)


def min_test_episodes_option(help: str, default: int | None = 0) -> Decorator:
    return click.option("--min-test-episodes", type=click.IntRange(min=0), default=default,
                        show_default=default is not None, help=help)


def frame_stride_option(help: str, default: int | None = 1) -> Decorator:
    return click.option("--frame-stride", type=click.IntRange(min=1), default=default,
                        show_default=default is not None, help=help)
