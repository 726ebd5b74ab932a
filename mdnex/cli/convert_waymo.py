"""``mdnex convert waymo``: WOMD Scenario / tf.Example, perception Frame and v2 Parquet inputs."""

from __future__ import annotations

import click

from mdnex.cli.convert import convert, print_summary
from mdnex.cli.options import (
    command_line,
    executor_options,
    force_option,
    out_option,
    quiet_option,
    window_options,
    workers_option,
)


@convert.command("waymo")
@click.option("--input", "inputs", multiple=True, required=True,
              help="TFRecord file, folder, glob or v2 Parquet root (repeatable).")
@out_option(help="Dataset folder (created or resumed).", file_okay=False)
@workers_option(help="Parallel work items.")
@window_options("Cut logs into windows of this length [s].")
@executor_options
@force_option()
@click.option("--resync", is_flag=True,
              help="Go on after damage in a TFRecord file: scan to the next valid record and convert what "
                   "follows, reporting each skipped byte range. Without it, reading stops at damage that breaks "
                   "the record chain, and a perception segment at any damage (docs/waymo.md).")
@quiet_option()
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
                            command=command_line())
    print_summary(summary)
