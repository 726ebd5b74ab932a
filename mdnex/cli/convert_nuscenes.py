"""``mdnex convert nuscenes``: raw nuScenes (tables, map expansion, CAN bus, CAM_FRONT) -> MD-NEX dataset."""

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


@convert.command("nuscenes")
@click.option("--dataroot", required=True, type=click.Path(file_okay=False), help="nuScenes dataroot folder.")
@click.option("--version", "version", default="v1.0-mini", show_default=True,
              type=click.Choice(["v1.0-mini", "v1.0-trainval", "v1.0-test", "v1.0-synth"]))
@out_option(help="Output dataset folder (created or resumed).", file_okay=False)
@click.option("--scenes", multiple=True, help="Scene names to convert (repeatable or comma-separated); default: all.")
@workers_option()
@window_options("Cut windows of this length [s] (default: one episode per scene).",
                "Window start spacing [s] (default: --window-s).")
@executor_options
@force_option()
@quiet_option(help="No progress bar.")
def convert_nuscenes_cmd(dataroot, version, out, scenes, workers, window_s, stride_s, executor, address, force, quiet):
    """Convert nuScenes scenes into OUT; a rerun converts only failed or missing scenes."""
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.io.outputs import check_output_folder

    check_output_folder(out, "dataset", [dataroot], force=force)

    if stride_s is not None and window_s is None:
        raise click.UsageError("--stride-s needs --window-s")
    names = [n.strip() for item in scenes for n in item.split(",") if n.strip()]
    s = convert_nuscenes(dataroot, version, out, scenes=names or None, workers=workers, window_s=window_s,
                         stride_s=stride_s, executor=executor, address=address, command=command_line(), quiet=quiet)
    print_summary(s)
