"""``mdnex synth``: write the embedded procedural world as raw nuScenes and Waymo files."""

from __future__ import annotations

import time

import click

from mdnex.cli import main
from mdnex.cli.options import force_option, out_option, quiet_option, seed_option, workers_option


def _formats(ctx, param, value: str) -> tuple:
    from mdnex.synth.run import FORMATS

    items = tuple(v.strip() for v in value.split(",") if v.strip())
    bad = [v for v in items if v not in FORMATS]
    if not items or bad:
        raise click.BadParameter(f"choose from {','.join(FORMATS)} (got {value!r})")
    return tuple(dict.fromkeys(items))


@main.command("synth")
@out_option(help="Output folder.", file_okay=False)
@click.option("--scenes", default=None, type=click.IntRange(min=1, max=2000),
              help="Scenes per product (nuScenes scenes, Waymo segments, WOMD scenarios).  [default: 24; "
                   "with --scale: 850 (trainval), 2000 (womd)]")
@seed_option(help="World seed.")
@click.option("--formats", default="nuscenes,waymo", show_default=True, callback=_formats,
              help="Comma-separated: nuscenes, waymo, bddx (BDD-X clips: video, info JSON, annotation CSV).")
@click.option("--no-images", is_flag=True, help="Skip camera rendering (tables, CAN, maps and labels only).")
@click.option("--scale", type=click.Choice(["trainval", "womd"]), default=None,
              help="Full-size tables without images (docs/scale.md): trainval = nuScenes v1.0-trainval rates "
                   "(all 12 sensors, sweeps), womd = WOMD scenarios only. Ignores --formats and --no-images.")
@workers_option(help="Processes; the files are identical for any worker count.", max_workers=256)
@force_option()
@quiet_option(help="No progress output.")
def synth(out: str, scenes: int | None, seed: int, formats: tuple, no_images: bool, scale: str | None, workers: int,
          force: bool, quiet: bool) -> None:
    """Generate the procedural town as DIR/nuscenes (v1.0-synth) and DIR/waymo (Scenario + Frame TFRecords)."""
    from mdnex.io.outputs import check_output_folder
    from mdnex.synth.run import SynthConfig, synthesize

    check_output_folder(out, "synth", force=force)
    if scale is not None:
        _scale(out, scale, scenes, seed, workers, quiet)
        return
    scenes = 24 if scenes is None else scenes

    cfg = SynthConfig(scenes=scenes, seed=seed, formats=formats, render=not no_images)
    done = [0]

    def tick(product, name):
        done[0] += 1
        if not quiet:
            click.echo(f"[{done[0]}] {product} {name}", err=True)

    t = time.perf_counter()
    summary = synthesize(out, cfg, progress=tick, workers=workers)
    sizes = ", ".join(f"{fmt} {sum(summary[fmt]['bytes'].values()) / 1e6:.1f} MB" for fmt in formats)
    click.echo(f"synth: {scenes} scenes per product ({sizes}) in {time.perf_counter() - t:.1f} s -> {out}")


def _scale(out: str, mode: str, scenes: int | None, seed: int, workers: int, quiet: bool) -> None:
    from mdnex.synth.scale import synthesize_scale

    done = [0]

    def tick(product, name):
        done[0] += 1
        if not quiet:
            click.echo(f"[{done[0]}] {product} {name}", err=True)

    t = time.perf_counter()
    summary = synthesize_scale(out, mode, scenes, seed=seed, workers=workers, tick=tick)
    product = "nuscenes" if mode == "trainval" else "waymo"
    rows = summary[product].get("rows", {})
    detail = f", sample_data {rows['sample_data']:,} rows" if "sample_data" in rows else ""
    click.echo(f"synth --scale {mode}: {summary['scenes']} scenes ({sum(summary[product]['bytes'].values()) / 1e6:.1f}"
               f" MB{detail}) in {time.perf_counter() - t:.1f} s -> {out}")
