"""``mdnex info``, ``mdnex validate`` and ``mdnex export-mcap``."""

from __future__ import annotations

import json
import sys

import click

from mdnex.cli import main
from mdnex.cli.options import json_option, out_option, quiet_option


def dataset_info(path: str) -> dict:
    """The summary that ``mdnex info --json`` prints."""
    from mdnex.io.reader import Dataset

    ds = Dataset(path)
    m = ds.manifest
    return {
        "path": str(ds.root),
        "format_version": m["format_version"],
        "package_version": m.get("package_version"),
        "fingerprint": m["fingerprint"],
        "episodes": m["counts"]["episodes"],
        "frames": m["counts"]["frames"],
        "agents": m["counts"]["agents"],
        "failed_items": m["counts"].get("failed_items", 0),
        "sources": m["sources"],
        "splits": m["splits"],
        "locations": m.get("locations", {}),
        "map_layers": m.get("map_layers", {}),
        **m.get("modalities", {}),
        "linked_episodes": len(m.get("links", {})),
        "created_by": m.get("created_by"),
    }


@main.command("info")
@click.argument("dataset", type=click.Path())
@json_option(help="Print one JSON object.")
def info(dataset: str, as_json: bool) -> None:
    """Summarise an MD-NEX dataset."""
    d = dataset_info(dataset)
    if as_json:
        click.echo(json.dumps(d, sort_keys=True))
        return
    for k, v in d.items():
        click.echo(f"{k:18s} {v}")


@main.command("validate")
@click.argument("dataset", type=click.Path())
@quiet_option()
def validate(dataset: str, quiet: bool) -> None:
    """Check every reference resolves and decodes, fingerprints and schemas match (exit 1 on problems)."""
    from mdnex.io.validate import validate_dataset

    problems = validate_dataset(dataset, progress=not quiet)
    for p in problems:
        click.echo(p)
    if problems:
        sys.exit(1)
    if not quiet:
        click.echo(f"{dataset}: ok")


@main.command("export-mcap")
@click.argument("dataset", type=click.Path())
@click.option("--episode", "episode_id", required=True, help="Episode id.")
@out_option(help="Output .mcap file.")
@click.option("--force", is_flag=True, help="Overwrite an existing file that is not an MCAP file.")
def export_mcap(dataset: str, episode_id: str, out: str, force: bool) -> None:
    """Export one episode to an MCAP file with Foxglove schemas."""
    from mdnex.io.mcap_export import export_episode
    from mdnex.io.outputs import check_output_file
    from mdnex.io.reader import Dataset

    check_output_file(out, [dataset], force=force)

    counts = export_episode(Dataset(dataset).episode(episode_id), out)
    click.echo(f"{out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
