"""``mdnex score``: open-loop scoring of a predictions Parquet (docs/submission.md)."""

from __future__ import annotations

import json

import click

from mdnex.cli import main
from mdnex.cli.options import json_option, out_option, rules_option, split_option


@main.command("score")
@click.argument("dataset", type=click.Path())
@click.option("--submission", required=True, type=click.Path(), help="Predictions Parquet (docs/submission.md).")
@split_option(help="Split the submission covers ('all' for every episode).")
@rules_option()
@out_option(help="Folder for summary.json and per_episode.parquet.")
@json_option(help="Print summary.json.")
def score_cmd(dataset, submission, split, rules, out, as_json):
    """Validate and score a SUBMISSION of per-frame predictions on DATASET."""
    from mdnex.cli.evaluate import headline
    from mdnex.eval.submission import score_submission

    summary = score_submission(dataset, submission, out, split=split, rules=rules)
    click.echo(json.dumps(summary, indent=2, sort_keys=True) if as_json else headline(summary))
