"""``mdnex subset``, ``mdnex split`` and ``mdnex check-overlap``."""

from __future__ import annotations

import json
import sys

import click

from mdnex.cli import main
from mdnex.cli.options import command_line, json_option, limit_option, min_test_episodes_option, seed_option
from mdnex.errors import MdnexError

MIN_TEST_HELP = "Test floor: move whole logs from train to test until met (recorded in manifest and card)."

def _csv(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    return tuple(p.strip() for p in text.split(",") if p.strip())


def _mode_option(f):
    f = click.option("--copy", "mode", flag_value="copy",
                     help="Materialise the episode folders (hard links, copies across file systems).")(f)
    return click.option("--link", "mode", flag_value="link", default=True,
                        help="Reference the source episodes from mdnex.json without copying (default).")(f)


def _summary(out: str, manifest: dict) -> str:
    splits = " / ".join(f"{k} {v}" for k, v in manifest["splits"].items())
    line = (f"wrote {out}: {manifest['counts']['episodes']} episodes ({splits}), "
            f"fingerprint {manifest['fingerprint'][:16]}")
    floor = (manifest.get("split") or {}).get("test_floor")
    if floor and floor.get("moved_episodes"):
        line += (f"; test floor {floor['min_test_episodes']}: moved {floor['moved_episodes']} episodes "
                 f"({len(floor['moved_groups'])} logs) from train to test")
    return line


@main.command("subset")
@click.option("--from", "inputs", multiple=True, required=True, type=click.Path(),
              help="Input dataset (repeat to merge several).")
@click.option("--to", "out", default=None, type=click.Path(), help="Output dataset folder.")
@click.option("--where", default=None, help="Selection expression, e.g. \"has_camera and route_length > 30\".")
@click.option("--sources", default=None, help="Keep only these sources (comma separated).")
@click.option("--exclude-sources", default=None, help="Drop these sources (comma separated).")
@click.option("--split", "splits", default=None, help="Keep only these splits (comma separated).")
@limit_option(help="At most this many episodes (seeded choice).")
@click.option("--fraction", type=float, default=None, help="Keep this fraction of the matches (seeded choice).")
@seed_option(help="Seed of every random choice.")
@_mode_option
@click.option("--preset", default=None, help="Named recipe (selection + split), e.g. md-nex-outdoor-nw.")
@click.option("--ratios", default=None, help="Also re-split the selection, e.g. train=0.8,val=0.1,test=0.1.")
@click.option("--by", default="log", show_default=True, help="Split grouping: log, episode, location, source_id.")
@min_test_episodes_option(help=MIN_TEST_HELP)
@click.option("--overwrite", is_flag=True, help="Replace an existing output dataset.")
@click.option("--reuse", is_flag=True, help="Keep an existing output built by the same recipe from the same inputs.")
@click.option("--dry-run", is_flag=True, help="Print what would be selected (per source and split); write nothing.")
def subset_cmd(inputs, out, where, sources, exclude_sources, splits, limit, fraction, seed, mode, preset,
               ratios, by, min_test_episodes, overwrite, reuse, dry_run) -> None:
    """Select, merge and (optionally) re-split datasets into a new dataset."""
    from mdnex.subset.build import load_sources, make_subset, plan_subset
    from mdnex.subset.presets import get_preset
    from mdnex.subset.select import Selection
    from mdnex.subset.split import SplitSpec, parse_ratios

    split_spec = None
    if preset:
        p = get_preset(preset)
        src = _csv(sources) if sources is not None else p.sources
        excl = tuple(_csv(exclude_sources) or ()) + p.exclude_sources
        sel = Selection(where=where, sources=src, exclude_sources=excl, exclude_tags=p.exclude_tags,
                        splits=_csv(splits), limit=limit, fraction=fraction, seed=seed)
        split_spec = SplitSpec(parse_ratios(ratios) if ratios else p.ratios, seed=seed, by=by,
                               stratify=p.stratify, min_test_episodes=min_test_episodes)
    else:
        sel = Selection(where=where, sources=_csv(sources), exclude_sources=_csv(exclude_sources) or (),
                        splits=_csv(splits), limit=limit, fraction=fraction, seed=seed)
        if ratios:
            split_spec = SplitSpec(parse_ratios(ratios), seed=seed, by=by, min_test_episodes=min_test_episodes)
        elif min_test_episodes:
            raise MdnexError("--min-test-episodes", "needs --ratios or --preset")
    if dry_run:
        chosen, extra = plan_subset(load_sources(list(inputs)), sel, split_spec, mode, preset)
        counts = chosen.groupby(["source", "split"]).size()
        for (src, sp), n in counts.items():
            click.echo(f"{src:12s} {sp:10s} {n}")
        click.echo(f"{len(chosen)} episodes would be selected ({chosen['log_id'].nunique()} logs)")
        return
    if out is None:
        raise MdnexError("--to", "an output folder is required (or use --dry-run)")
    manifest = make_subset(list(inputs), out, sel, split_spec, mode=mode, command=command_line(),
                           preset=preset, overwrite=overwrite, reuse=reuse)
    click.echo(_summary(out, manifest))


@main.command("split")
@click.argument("dataset", type=click.Path())
@click.option("--to", "out", required=True, type=click.Path(), help="Output dataset folder.")
@click.option("--ratios", default="train=0.825,val=0.125,test=0.05", show_default=True,
              help="Split ratios (or counts) by name.")
@seed_option()
@click.option("--by", default="log", show_default=True, help="Grouping kept whole: log, episode, location, source_id.")
@click.option("--stratify", default="source", show_default=True, help="Stratify by this column ('none' to disable).")
@min_test_episodes_option(help=MIN_TEST_HELP)
@_mode_option
@click.option("--overwrite", is_flag=True, help="Replace an existing output dataset.")
def split_cmd(dataset, out, ratios, seed, by, stratify, min_test_episodes, mode, overwrite) -> None:
    """Deterministic split of DATASET by whole logs, written into the output's split column."""
    from mdnex.subset.build import make_subset
    from mdnex.subset.select import Selection
    from mdnex.subset.split import SplitSpec, parse_ratios

    spec = SplitSpec(parse_ratios(ratios), seed=seed, by=by,
                     stratify=None if stratify in ("none", "") else stratify, min_test_episodes=min_test_episodes)
    manifest = make_subset([dataset], out, Selection(seed=seed), spec, mode=mode, command=command_line(),
                           overwrite=overwrite)
    click.echo(_summary(out, manifest))


@main.command("check-overlap")
@click.argument("dataset_a", type=click.Path())
@click.argument("dataset_b", type=click.Path())
@click.option("--split-a", default=None, help="Compare only these splits of A (comma separated).")
@click.option("--split-b", default=None, help="Compare only these splits of B (comma separated).")
@click.option("--checks", default="log,fingerprint,geography", show_default=True)
@click.option("--geo-sources", default="nuscenes", show_default=True,
              help="Sources whose global frame is shared per location (geography check).")
@click.option("--min-overlap-m2", type=float, default=0.0, show_default=True,
              help="Shared box area that counts as overlapping ground [m^2].")
@click.option("--path-buffer-m", type=float, default=None,
              help="Refine box overlaps: ego paths must come this close [m] (reads the frames of candidates).")
@click.option("--max-listed", type=int, default=50, show_default=True)
@json_option(help="Print the full report as one JSON object.")
def check_overlap_cmd(dataset_a, dataset_b, split_a, split_b, checks, geo_sources, min_overlap_m2, path_buffer_m,
                      max_listed, as_json) -> None:
    """Leakage between two datasets by log id, episode fingerprint and geography (exit 1 on overlap)."""
    from mdnex.io.reader import Dataset
    from mdnex.subset.overlap import OverlapOptions, check_overlap, format_report

    def table(path, splits):
        df = datasets[path].episodes
        if splits:
            want = _csv(splits)
            df = df[df["split"].isin(want)]
            if df.empty:
                raise MdnexError(path, f"no episodes in split {','.join(want)}")
        return df

    def path_loader(ds):
        def load(eid: str):
            fr = ds.episode(eid).frames(columns=["global_x_m", "global_y_m"])
            return fr[["global_x_m", "global_y_m"]].to_numpy(float)
        return load

    try:
        opts = OverlapOptions(checks=_csv(checks), geo_sources=_csv(geo_sources) or (),
                              min_overlap_m2=min_overlap_m2, max_listed=max_listed, path_buffer_m=path_buffer_m)
    except ValueError as e:
        raise MdnexError("check-overlap", str(e)) from None
    datasets = {p: Dataset(p) for p in (dataset_a, dataset_b)}
    report = check_overlap(table(dataset_a, split_a), table(dataset_b, split_b), opts,
                           path_loader(datasets[dataset_a]), path_loader(datasets[dataset_b]))
    if as_json:
        click.echo(json.dumps(report, sort_keys=True, default=str))
    else:
        for line in format_report(report, max_listed):
            click.echo(line)
    sys.exit(1 if report["overlap"] else 0)
