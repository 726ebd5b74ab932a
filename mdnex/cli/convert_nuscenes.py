"""``mdnex convert nuscenes``: raw nuScenes (tables, map expansion, CAN bus, CAM_FRONT) -> MD-NEX dataset."""

from __future__ import annotations

import sys

import click

from mdnex.cli.convert import convert
from mdnex.parallel import EXECUTORS


@convert.command("nuscenes")
@click.option("--dataroot", required=True, type=click.Path(file_okay=False), help="nuScenes dataroot folder.")
@click.option("--version", "version", default="v1.0-mini", show_default=True,
              type=click.Choice(["v1.0-mini", "v1.0-trainval", "v1.0-test", "v1.0-synth"]))
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Output dataset folder (created or resumed).")
@click.option("--scenes", multiple=True, help="Scene names to convert (repeatable or comma-separated); default: all.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--window-s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Cut windows of this length [s] (default: one episode per scene).")
@click.option("--stride-s", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Window start spacing [s] (default: --window-s).")
@click.option("--executor", type=click.Choice(EXECUTORS), default="local", show_default=True)
@click.option("--address", default=None, help="Ray cluster address (with --executor ray).")
@click.option("--force", is_flag=True, help="Write into a non-empty folder mdnex did not make (never deletes).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def convert_nuscenes_cmd(dataroot, version, out, scenes, workers, window_s, stride_s, executor, address, force, quiet):
    """Convert nuScenes scenes into OUT; a rerun converts only failed or missing scenes."""
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.io.outputs import check_output_folder

    check_output_folder(out, "dataset", [dataroot], force=force)

    if stride_s is not None and window_s is None:
        raise click.UsageError("--stride-s needs --window-s")
    command = " ".join(["mdnex", "convert", "nuscenes", *sys.argv[3:]]) if len(sys.argv) > 3 else "convert nuscenes"
    names = [n.strip() for item in scenes for n in item.split(",") if n.strip()]
    s = convert_nuscenes(dataroot, version, out, scenes=names or None, workers=workers, window_s=window_s,
                         stride_s=stride_s, executor=executor, address=address, command=command, quiet=quiet)
    click.echo(f"nuscenes {version}: {s['converted']} scenes converted ({s['episodes']} episodes), "
               f"{s['skipped']} already done, {len(s['failed'])} failed -> {out}")
    for name, err in sorted(s["failed"].items()):
        click.echo(f"failed {name}: {err}", err=True)
    if s["failed"]:
        sys.exit(1)
