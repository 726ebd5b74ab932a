"""``mdnex convert scenarionet``: import a ScenarioNet dataset folder (restricted unpickling)."""

from __future__ import annotations

import sys

import click

from mdnex.cli import quiet_option
from mdnex.cli.convert import convert
from mdnex.cli.convert_waymo import print_summary


@convert.command("scenarionet")
@click.option("--input", "input_dir", required=True, type=click.Path(file_okay=False),
              help="ScenarioNet folder (dataset_summary.pkl + scenario pickles, or sd_*.pkl files).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset folder (created or resumed).")
@click.option("--workers", default=1, show_default=True, type=int, help="Parallel scenarios.")
@click.option("--window-s", type=float, default=None, help="Cut logs into windows of this length [s].")
@click.option("--stride-s", type=float, default=None, help="Window start spacing [s] (default: window length).")
@quiet_option
def convert_scenarionet_cmd(input_dir, out, workers, window_s, stride_s, quiet) -> None:
    """Import ScenarioNet scenarios into an MD-NEX dataset."""
    from mdnex.converters.scenarionet.importer import convert_scenarionet

    summary = convert_scenarionet(input_dir, out, workers=workers, window_s=window_s, stride_s=stride_s,
                                  quiet=quiet, command="mdnex convert scenarionet " + " ".join(sys.argv[3:]))
    print_summary("scenarionet", summary)
