"""``mdnex convert bddx``: the BDD-X annotation CSV with BDD100K videos and info files."""

from __future__ import annotations

import click

from mdnex.cli.convert import convert, print_summary
from mdnex.cli.options import command_line, force_option, out_option, quiet_option, window_options, workers_option


@convert.command("bddx")
@click.option("--annotations", required=True, type=click.Path(dir_okay=False),
              help="BDD-X annotation CSV (BDD-X-Annotations_v1.csv), read as it is.")
@click.option("--videos", default=None, type=click.Path(file_okay=False),
              help="Folder of the clips (<videoid>.mov / .mp4). Without it every clip is annotation-only.")
@click.option("--info", "info", default=None, type=click.Path(file_okay=False),
              help="Folder of BDD100K info files (<videoid>.json): GPS/IMU for the ego track.")
@click.option("--splits", default=None, type=click.Path(file_okay=False),
              help="Folder with train.txt / val.txt / test.txt (<index>_<videoid> lines).")
@out_option(help="Dataset folder (created or resumed).", file_okay=False)
@workers_option(help="Parallel clips.")
@window_options("Cut clips into windows of this length [s].")
@force_option()
@quiet_option()
def convert_bddx_cmd(annotations, videos, info, splits, out, workers, window_s, stride_s, force, quiet) -> None:
    """Convert BDD-X clips into MD-NEX episodes (no map, no agents) and annotation-only records.

    Each defective action of the CSV is skipped with a warning naming its line and column; a missing
    or unreadable video is a failed ledger entry (exit 1) and a rerun converts only what failed.
    """
    from pathlib import Path

    from mdnex.converters.bddx.convert import Inputs, convert_bddx
    from mdnex.io.outputs import check_output_folder

    ins = [p for p in (annotations, videos, info, splits) if p and Path(p).exists()]
    check_output_folder(out, "dataset", [Path(p) if Path(p).is_dir() else Path(p).parent for p in ins], force=force)
    s = convert_bddx(Inputs(annotations, videos, info, splits), out, workers=workers, window_s=window_s,
                     stride_s=stride_s, quiet=quiet, command=command_line(),
                     warn=lambda line: click.echo(f"warning: {line}", err=True))
    print_summary(s)
