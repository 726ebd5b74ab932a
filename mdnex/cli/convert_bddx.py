"""``mdnex convert bddx``: the BDD-X annotation CSV with BDD100K videos and info files."""

from __future__ import annotations

import sys

import click

from mdnex.cli import quiet_option
from mdnex.cli.convert import convert


@convert.command("bddx")
@click.option("--annotations", required=True, type=click.Path(dir_okay=False),
              help="BDD-X annotation CSV (BDD-X-Annotations_v1.csv), read as it is.")
@click.option("--videos", default=None, type=click.Path(file_okay=False),
              help="Folder of the clips (<videoid>.mov / .mp4). Without it every clip is annotation-only.")
@click.option("--info", "info", default=None, type=click.Path(file_okay=False),
              help="Folder of BDD100K info files (<videoid>.json): GPS/IMU for the ego track.")
@click.option("--splits", default=None, type=click.Path(file_okay=False),
              help="Folder with train.txt / val.txt / test.txt (<index>_<videoid> lines).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset folder (created or resumed).")
@click.option("--workers", default=1, show_default=True, type=int, help="Parallel clips.")
@click.option("--window-s", type=float, default=None, help="Cut clips into windows of this length [s].")
@click.option("--stride-s", type=float, default=None, help="Window start spacing [s] (default: window length).")
@click.option("--force", is_flag=True, help="Write into a non-empty folder mdnex did not make (never deletes).")
@quiet_option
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
                     stride_s=stride_s, quiet=quiet, command="mdnex convert bddx " + " ".join(sys.argv[3:]),
                     warn=lambda line: click.echo(f"warning: {line}", err=True))
    for item, msg in sorted(s["failed"].items()):
        click.echo(f"failed: {msg}", err=True)
    d = s["defects"]
    click.echo(f"bddx: {s['rows']} CSV rows ({s['empty_rows']} empty), {s['items']} clips, {s['actions']} actions; "
               f"skipped actions: {d['cells_empty']} with empty cells, {d['time_not_numeric']} with a non-numeric "
               f"time, {d['end_before_start']} ending before they start; {s['episode_records']} clips as episodes "
               f"({s['converted']} converted, {s['skipped']} already done, {len(s['failed'])} failed), "
               f"{s['annotation_only']} annotation-only; dataset has {s['manifest']['counts']['episodes']} episodes")
    if s["failed"]:
        sys.exit(1)
