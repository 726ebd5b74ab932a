"""``mdnex convert waymo``: WOMD Scenario / tf.Example, perception Frame and v2 Parquet inputs."""

from __future__ import annotations

import sys

import click

from mdnex.cli import quiet_option
from mdnex.cli.convert import convert


def print_summary(name: str, summary: dict) -> None:
    """One line per failed item, then one summary line; exit 1 when any item failed."""
    for item, msg in sorted(summary["failed"].items()):
        click.echo(f"failed: {msg}", err=True)
    click.echo(f"{name}: {summary['items']} items, {summary['converted']} converted, {summary['skipped']} already done, "
               f"{len(summary['failed'])} failed; {summary['episodes_written']} episodes written; "
               f"dataset has {summary['manifest']['counts']['episodes']} episodes")
    if summary["failed"]:
        sys.exit(1)


@convert.command("waymo")
@click.option("--input", "inputs", multiple=True, required=True,
              help="TFRecord file, folder, glob or v2 Parquet root (repeatable).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset folder (created or resumed).")
@click.option("--workers", default=1, show_default=True, type=int, help="Parallel work items.")
@click.option("--window-s", type=float, default=None, help="Cut logs into windows of this length [s].")
@click.option("--stride-s", type=float, default=None, help="Window start spacing [s] (default: window length).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--address", default=None, help="Ray cluster address (with --executor ray).")
@click.option("--force", is_flag=True, help="Write into a non-empty folder mdnex did not make (never deletes).")
@click.option("--resync", is_flag=True,
              help="Go on after damage in a TFRecord file: scan to the next valid record and convert what "
                   "follows, reporting each skipped byte range. Without it, reading stops at damage that breaks "
                   "the record chain, and a perception segment at any damage (docs/waymo.md).")
@quiet_option
def convert_waymo_cmd(inputs, out, workers, window_s, stride_s, executor, address, force, resync, quiet) -> None:
    """Convert Waymo Open Dataset files (motion and perception) into an MD-NEX dataset.

    The records before a damaged or truncated part of a TFRecord file convert; the damage is one
    failed item naming the file and the byte offset of the bad record.
    """
    from pathlib import Path

    from mdnex.converters.waymo.convert import convert_waymo
    from mdnex.io.outputs import check_output_folder

    # folders are read whole, so the output must not lie inside one; a glob reads only its matches
    check_output_folder(out, "dataset", [p for p in inputs if Path(p).exists()], force=force)

    summary = convert_waymo(list(inputs), out, workers=workers, window_s=window_s, stride_s=stride_s,
                            executor=executor, address=address, quiet=quiet, resync=resync,
                            command="mdnex convert waymo " + " ".join(sys.argv[3:]))
    print_summary("waymo", summary)
