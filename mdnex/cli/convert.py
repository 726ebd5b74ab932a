"""``mdnex convert``: the group of source converters (nuscenes, waymo, scenarionet, bddx)."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

import click

from mdnex.cli import main

if TYPE_CHECKING:
    from mdnex.converters.summary import ConversionSummary


@main.group("convert")
def convert() -> None:
    """Convert raw nuScenes / Waymo / ScenarioNet data into an MD-NEX dataset."""


def print_summary(summary: ConversionSummary) -> None:
    """One line per failed item, then the summary line; exit 1 when any item failed."""
    for _, msg in sorted(summary.failed.items()):
        click.echo(f"failed: {msg}", err=True)
    click.echo(summary.line())
    if summary.failed:
        sys.exit(1)
