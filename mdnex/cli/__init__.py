"""The ``mdnex`` command line. Each command lives in its own module below and attaches to :data:`main`;
the options several commands share are built in :mod:`mdnex.cli.options`."""

from __future__ import annotations

import importlib
import sys

import click

from mdnex import __version__
from mdnex.cli.options import ARGV_KEY
from mdnex.errors import MdnexError

COMMAND_MODULES = (
    "dataset", "synth", "convert", "convert_nuscenes", "convert_waymo", "convert_scenarionet", "convert_bddx",
    "subset", "evaluate", "score", "models", "train", "leaderboard", "ablate", "reproduce",
)


class MdnexGroup(click.Group):
    """Turns :class:`MdnexError` into one line on stderr and exit code 2, never a traceback, and keeps
    the arguments it was started with for :func:`mdnex.cli.options.command_line`."""

    def make_context(self, info_name, args, parent=None, **extra):
        argv = tuple(args)  # before parsing consumes them
        ctx = super().make_context(info_name, args, parent=parent, **extra)
        if parent is None:  # the whole command line, not a subgroup's part of it
            ctx.meta[ARGV_KEY] = argv
        return ctx

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except MdnexError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)


@click.group(cls=MdnexGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="mdnex")
def main() -> None:
    """mdnex: dataset toolkit and benchmark harness for the MD-NEX Outdoor-Driving benchmark."""


for _name in COMMAND_MODULES:
    try:
        importlib.import_module(f"mdnex.cli.{_name}")
    except ModuleNotFoundError as _e:  # an optional part that is not installed
        if _e.name != f"mdnex.cli.{_name}":
            raise
