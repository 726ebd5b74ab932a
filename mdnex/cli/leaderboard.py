"""``mdnex leaderboard``: tables over ``mdnex evaluate`` output folders."""

from __future__ import annotations

from pathlib import Path

import click

from mdnex.cli import main


@main.command("leaderboard")
@click.argument("results_dirs", nargs=-1, required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("--table", "table", type=click.Choice(["sota", "ablations", "full"]), default="sota",
              show_default=True, help="Headline table, ablation Table 1, or every metric.")
@click.option("--format", "fmt", type=click.Choice(["md", "latex", "csv", "html", "json"]), default="md",
              show_default=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write here instead of stdout.")
@click.option("--refuse-mixed", is_flag=True,
              help="Fail when results differ in rules or dataset (default: one table per combination).")
def leaderboard_cmd(results_dirs, table, fmt, out, refuse_mixed) -> None:
    """One row per evaluated model with 95% CIs, tie-banded ranks, rules version and dataset fingerprint."""
    from mdnex.io.atomic import write_bytes_atomic
    from mdnex.leaderboard.results import load_results
    from mdnex.leaderboard.tables import build_tables, render

    results = load_results(results_dirs)
    text = render(build_tables(results, table, refuse_mixed=refuse_mixed), fmt)
    if out is None:
        click.echo(text, nl=not text.endswith("\n"))
    else:
        write_bytes_atomic(out, text.encode())
        click.echo(f"wrote {out}", err=True)
