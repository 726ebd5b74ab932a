"""``mdnex score``: open-loop scoring of a predictions Parquet (docs/submission.md)."""

from __future__ import annotations

import json

import click

from mdnex.cli import main
from mdnex.metrics.rules import DEFAULT_RULES


@main.command("score")
@click.argument("dataset", type=click.Path())
@click.option("--submission", required=True, type=click.Path(), help="Predictions Parquet (docs/submission.md).")
@click.option("--split", default="test", show_default=True, help="Split the submission covers ('all' for every episode).")
@click.option("--rules", default=DEFAULT_RULES, show_default=True, help="Rules version or path to a rules YAML.")
@click.option("--out", "out", required=True, type=click.Path(), help="Folder for summary.json and per_episode.parquet.")
@click.option("--json", "as_json", is_flag=True, help="Print summary.json.")
def score_cmd(dataset, submission, split, rules, out, as_json):
    """Validate and score a SUBMISSION of per-frame predictions on DATASET."""
    from mdnex.cli.evaluate import headline
    from mdnex.eval.submission import score_submission

    summary = score_submission(dataset, submission, out, split=split, rules=rules)
    click.echo(json.dumps(summary, indent=2, sort_keys=True) if as_json else headline(summary))
