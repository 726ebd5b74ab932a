"""``mdnex convert scenarionet``: import a ScenarioNet dataset folder (restricted unpickling)."""

from __future__ import annotations

import click

from mdnex.cli.convert import convert, print_summary
from mdnex.cli.options import command_line, out_option, quiet_option, window_options, workers_option


@convert.command("scenarionet")
@click.option("--input", "input_dir", required=True, type=click.Path(file_okay=False),
              help="ScenarioNet folder (dataset_summary.pkl + scenario pickles, or sd_*.pkl files).")
@out_option(help="Dataset folder (created or resumed).", file_okay=False)
@workers_option(help="Parallel scenarios.")
@window_options("Cut logs into windows of this length [s].")
@quiet_option()
def convert_scenarionet_cmd(input_dir, out, workers, window_s, stride_s, quiet) -> None:
    """Import ScenarioNet scenarios into an MD-NEX dataset."""
    from mdnex.converters.scenarionet.importer import convert_scenarionet

    summary = convert_scenarionet(input_dir, out, workers=workers, window_s=window_s, stride_s=stride_s,
                                  quiet=quiet, command=command_line())
    print_summary(summary)
