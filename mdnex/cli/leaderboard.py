"""``mdnex leaderboard``: tables over ``mdnex evaluate`` output folders."""

from __future__ import annotations

from pathlib import Path

import click

from mdnex.cli import main


@main.command("leaderboard")
@click.argument("results_dirs", nargs=-1, required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("--table", "table", type=click.Choice(["sota", "ablations", "full", "scenarios"]), default="sota",
              show_default=True,
              help="Headline table, ablation Table 1, every metric, or one row per model and scenario type "
                   "(needs --data).")
@click.option("--data", "data", multiple=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="The evaluated dataset folder (repeatable; matched to the results by fingerprint): its "
                   "episodes table gives each episode's scenario type (--table scenarios).")
@click.option("--format", "fmt", type=click.Choice(["md", "latex", "csv", "html", "json"]), default="md",
              show_default=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write here instead of stdout.")
@click.option("--refuse-mixed", is_flag=True,
              help="Fail when results differ in rules or dataset (default: one table per combination).")
def leaderboard_cmd(results_dirs, table, data, fmt, out, refuse_mixed) -> None:
    """One row per evaluated model with 95% CIs, tie-banded ranks, rules version and dataset fingerprint."""
    from mdnex.io.atomic import write_bytes_atomic
    from mdnex.leaderboard.results import load_results
    from mdnex.leaderboard.tables import build_tables, render

    if data and table != "scenarios":
        raise click.UsageError("--data is read by --table scenarios only")
    results = load_results(results_dirs)
    if table == "scenarios":
        from mdnex.leaderboard.scenarios import load_scenarios, scenario_tables

        tables = scenario_tables(results, dict(load_scenarios(d) for d in data), refuse_mixed=refuse_mixed)
    else:
        tables = build_tables(results, table, refuse_mixed=refuse_mixed)
    text = render(tables, fmt)
    if out is None:
        click.echo(text, nl=not text.endswith("\n"))
    else:
        write_bytes_atomic(out, text.encode())
        click.echo(f"wrote {out}", err=True)
