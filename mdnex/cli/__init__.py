"""The ``mdnex`` command line. Each command lives in its own module below and attaches to :data:`main`."""

from __future__ import annotations

import importlib
import sys

import click

from mdnex import __version__
from mdnex.errors import MdnexError

COMMAND_MODULES = (
    "dataset", "synth", "convert", "convert_nuscenes", "convert_waymo", "convert_scenarionet", "convert_bddx",
    "subset", "evaluate", "score", "models", "train", "leaderboard", "ablate", "reproduce",
)


class MdnexGroup(click.Group):
    """Turns :class:`MdnexError` into one line on stderr and exit code 2, never a traceback."""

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


def quiet_option(f):
    return click.option("-q", "--quiet", is_flag=True, help="No progress bars.")(f)


for _name in COMMAND_MODULES:
    try:
        importlib.import_module(f"mdnex.cli.{_name}")
    except ModuleNotFoundError as _e:  # an optional part that is not installed
        if _e.name != f"mdnex.cli.{_name}":
            raise
