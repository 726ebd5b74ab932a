"""Data cards: ``README.md`` with Hugging Face style YAML front matter, plus PNG plots beside it.

``write_data_card(root)`` reads only the dataset's manifest, its episodes table and a
bounded, seeded sample of per-episode columns (agent classes, interpolation flags), so it
stays cheap on large datasets. Plots: ``card_sources.png`` (episodes per source and split),
``card_speed.png``, ``card_route_length.png``, ``card_curvature.png``.
"""

from __future__ import annotations

import functools
import json
import string
from collections import Counter, defaultdict
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.compute as pc
import yaml

from mdnex import __version__, paths
from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.io.atomic import write_bytes_atomic
from mdnex.io.reader import Dataset, Episode
from mdnex.subset import plots
from mdnex.subset.overlap import OverlapOptions, _refine_by_path, check_overlap
from mdnex.subset.presets import REPORTED_COUNTS
from mdnex.subset.select import seeded_rank

SCAN_PER_SOURCE = 200
"""Episodes per source whose agents / frames columns are read for the class table and gap audit."""

PLOTS = {
    "sources": "card_sources.png",
    "speed": "card_speed.png",
    "route_length": "card_route_length.png",
    "curvature": "card_curvature.png",
}

TERMS = {
    "nuscenes": ("nuScenes", "nuScenes Terms of Use (https://www.nuscenes.org/terms-of-use): "
                 "data by Motional, free for non-commercial use only, account and agreement required"),
    "waymo": ("Waymo Open Dataset", "Waymo Open Dataset terms (https://waymo.com/open/terms/): "
              "non-commercial use, licensed separately from the Apache-2.0 code"),
    "scenarionet": ("ScenarioNet conversions", "inherit the terms of the dataset each scenario was converted "
                    "from (nuScenes, Waymo, ...)"),
    "bddx": ("BDD-X", "BDD-X / BDD100K terms of use (non-commercial research)"),
}

HF_SOURCE_IDS = {"nuscenes": "nuscenes", "waymo": "waymo-open-dataset", "scenarionet": "scenarionet",
                 "bddx": "bdd-x"}


def _size_category(n: int) -> str:
    for bound, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"),
                        (1_000_000, "100K<n<1M")):
        if n < bound:
            return name
    return "n>1M"


@functools.cache
def _template(name: str) -> string.Template:
    """``templates/<name>``, shipped with the package and read once: the card's fixed layout and prose,
    with ``$name`` placeholders for what :func:`render_card` computes."""
    return string.Template(resources.files("mdnex.subset").joinpath("templates").joinpath(name)
                           .read_text(encoding="utf-8"))


def _lines(lines: list[str]) -> str:
    """``lines`` for a template placeholder, each ending in a newline ("" for none)."""
    return "".join(line + "\n" for line in lines)


def _md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _sample(df: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    """Up to SCAN_PER_SOURCE episodes per source, chosen by a seeded hash of the id."""
    parts = []
    for _, g in df.groupby("source", sort=True):
        if len(g) > SCAN_PER_SOURCE:
            g = g.iloc[np.argsort(seeded_rank(g["episode_id"], seed), kind="stable")[:SCAN_PER_SOURCE]]
        parts.append(g)
    return pd.concat(parts) if parts else df


def _true_count(col) -> int:
    """Number of true values in an Arrow boolean column (nulls count as false)."""
    return int(pc.sum(pc.fill_null(col, False).cast("int64")).as_py() or 0)


def _scan(ds, df: pd.DataFrame) -> dict:
    """Class mapping pairs and interpolation / gap counts over a per-source sample."""
    classes: dict[str, Counter] = defaultdict(Counter)
    gaps: dict[str, Counter] = defaultdict(Counter)
    unreadable = 0
    for row in _sample(df).to_dict("records"):
        src = row["source"]
        try:
            ep = Episode(ds.episode_root(row["episode_id"]), row)
            ag = ep.table("agents", ["track_id", "source_class", "agent_class", "interpolated"])
            fr = ep.table("frames", ["pose_interpolated", "can_interpolated", "has_image"])
        except MdnexError:
            unreadable += 1
            continue
        g = gaps[src]
        g["episodes"] += 1
        g["frames"] += fr.num_rows
        g["pose_interpolated"] += _true_count(fr.column("pose_interpolated"))
        g["can_interpolated"] += _true_count(fr.column("can_interpolated"))
        g["frames_without_image"] += fr.num_rows - _true_count(fr.column("has_image"))
        g["agent_rows"] += ag.num_rows
        g["agent_rows_interpolated"] += _true_count(ag.column("interpolated"))
        if ag.num_rows:
            # one vote per track: its first row's classes
            _, first = np.unique(np.asarray(ag.column("track_id").to_pylist(), dtype=object).astype(str),
                                 return_index=True)
            sc = np.asarray(ag.column("source_class").to_pylist(), dtype=object)[first]
            ac = np.asarray(ag.column("agent_class").to_pylist(), dtype=object)[first]
            classes[src].update(zip(map(str, sc), map(str, ac)))
    return {"classes": classes, "gaps": gaps, "unreadable": unreadable}


def _lineage_summary(df: pd.DataFrame) -> dict[str, dict[str, Counter]]:
    """Per source: top-level lineage keys with their (stringified scalar) values and counts."""
    out: dict[str, dict[str, Counter]] = defaultdict(lambda: defaultdict(Counter))
    for src, text in zip(df["source"], df["lineage_json"]):
        try:
            # a missing lineage arrives as None or NaN depending on the pandas string dtype
            lin = json.loads(text) if isinstance(text, str) and text else {}
            if not isinstance(lin, dict):
                raise ValueError
        except ValueError:
            out[src]["(unparseable lineage)"]["yes"] += 1
            continue
        for k, v in lin.items():
            if isinstance(v, (str, int, float, bool)) or v is None:
                out[src][k][str(v)[:80]] += 1
            elif isinstance(v, dict):
                # scalar entries by value; nested ones by name only (they tend to vary per episode)
                flat = [f"{kk}={v[kk]}" for kk in sorted(v)
                        if isinstance(v[kk], (str, int, float, bool)) or v[kk] is None][:8]
                nested = [f"+{kk}" for kk in sorted(v) if not (isinstance(v[kk], (str, int, float, bool))
                                                                or v[kk] is None)][:6]
                out[src][k][", ".join(flat + nested)[:160]] += 1
            else:
                out[src][k][f"list of {len(v)}"] += 1
    return out


def synthetic_sources(df: pd.DataFrame) -> list[str]:
    """Sources with synthetic episodes: a ``synth`` source dataset, a ``synthetic`` tag, or raw files
    (absolute paths) below an ``mdnex synth`` output folder."""
    found = set(df.loc[df["source_dataset"].fillna("").str.lower().str.contains("synth"), "source"])
    found |= set(df.loc[df["tags"].map(lambda t: t is not None and "synthetic" in list(t)), "source"])
    seen: dict[Path, bool] = {}
    for src, files in zip(df["source"], df["source_files"]):
        if src in found or files is None or not len(files):
            continue
        p = Path(str(files[0]))
        if not p.is_absolute():
            continue
        for parent in list(p.parents)[:4]:
            if parent not in seen:
                seen[parent] = (parent / paths.SYNTH_MANIFEST).is_file()
            if seen[parent]:
                found.add(src)
                break
    return sorted(found)


def _plots(root: Path, df: pd.DataFrame) -> dict[str, str]:
    sources = sorted(df["source"].unique())
    splits = [s for s in C.SPLITS if s in set(df["split"])]
    ct = pd.crosstab(df["source"], df["split"]).reindex(index=sources, columns=splits, fill_value=0)
    blobs = {
        "sources": plots.bar_chart("Episodes per source and split", sources,
                                   {s: ct[s].tolist() for s in splits}),
        "speed": plots.histogram("Mean speed per episode", {s: df.loc[df.source == s, "mean_speed_mps"].to_numpy()
                                                            for s in sources}, "mean speed [m/s]"),
        "route_length": plots.histogram("Route length per episode",
                                        {s: df.loc[df.source == s, "route_length_m"].to_numpy() for s in sources},
                                        "route length [m]"),
        "curvature": plots.histogram("Mean |curvature| per episode",
                                     {s: df.loc[df.source == s, "mean_abs_curvature_1pm"].to_numpy()
                                      for s in sources}, "mean |curvature| [1/m]"),
    }

    for key, blob in blobs.items():
        write_bytes_atomic(root / PLOTS[key], blob)
    return dict(PLOTS)


def _stats_row(v: np.ndarray) -> list[str]:
    v = v[np.isfinite(v)]
    if not v.size:
        return ["-"] * 4
    return [f"{np.min(v):.2f}", f"{np.median(v):.2f}", f"{np.mean(v):.2f}", f"{np.max(v):.2f}"]


LEAK_PATH_BUFFER_M = 5.0
"""Ego paths of two episodes closer than this [m] count as driving the same road."""
MAX_LEAK_PAIRS = 5000
"""Above this many box pairs the card skips the path refinement (it reads frames per pair)."""


def _leakage_rows(ds, df: pd.DataFrame) -> list[list]:
    """Train-vs-val/test overlap rows (``mdnex check-overlap`` on the splits of this dataset)."""
    present = set(df["split"])
    if C.Split.TRAIN not in present or not ({C.Split.VAL, C.Split.TEST} & present):
        return []
    rows_by_id = df.set_index("episode_id", drop=False)

    def path(eid: str) -> np.ndarray:
        try:
            ep = Episode(ds.episode_root(eid), rows_by_id.loc[eid].to_dict())
            return ep.frames(columns=["global_x_m", "global_y_m"]).to_numpy(float)
        except MdnexError:
            return np.zeros((0, 2))

    rows = []
    for other in (C.Split.VAL, C.Split.TEST):
        if other not in present:
            continue
        rep = check_overlap(df[df["split"] == C.Split.TRAIN], df[df["split"] == other])
        ground = rep["shared_ground"]
        if len(ground) <= MAX_LEAK_PAIRS:
            near = _refine_by_path(ground, OverlapOptions(path_buffer_m=LEAK_PATH_BUFFER_M), path, path)
            near_text = f"{len(near)} ({len({p['episode_b'] for p in near})} {other} episodes)"
        else:
            near_text = "not computed (too many pairs)"
        rows.append([f"train vs {other}", len(rep["shared_logs"]), len(rep["shared_fingerprints"]),
                     f"{len(ground)} ({len({p['episode_b'] for p in ground})} of "
                     f"{int((df['split'] == other).sum())} {other} episodes)", near_text])
    return rows


def _leakage_section(rows: list[list]) -> list[str]:
    if not rows:
        return []
    return ["## Leakage checks", "",
            "Between the splits of this dataset (`mdnex check-overlap DS DS --split-a train --split-b test`). "
            "Shared ground compares only sources with one global frame per location (nuScenes): episodes of "
            "different logs whose global extents intersect, and among those the pairs whose ego paths come "
            f"within {LEAK_PATH_BUFFER_M:g} m (`--path-buffer-m {LEAK_PATH_BUFFER_M:g}`).", "",
            _md_table(["pair", "shared logs", "identical episodes", "intersecting extents (pairs)",
                       f"paths within {LEAK_PATH_BUFFER_M:g} m (pairs)"], rows), ""]


def _composition_section(preset: str | None, df: pd.DataFrame, sources: list[str]) -> list[str]:
    """For a preset with published split sizes: episodes per source and split as built, beside the
    paper's counts (labelled reported; the paper gives them for all sources together)."""
    reported = dict(REPORTED_COUNTS.get(preset or "", ()))
    if not reported:
        return []
    splits = list(reported)
    ct = pd.crosstab(df["source"], df["split"]).reindex(index=sources, columns=splits, fill_value=0)
    rows = [[s, "built"] + [int(ct.loc[s, c]) for c in splits] + [int(ct.loc[s].sum())] for s in sources]
    rows += [["**all**", "built"] + [int(ct[c].sum()) for c in splits] + [int(ct.values.sum())]]
    rows += [["**all**", "reported"] + [f"{reported[c]:,}" for c in splits] + [f"{sum(reported.values()):,}"]]
    return ["### Composition (preset `" + preset + "`)", "",
            "Episodes per source and split in this build; the `reported` row is the split the paper reports "
            "for the MD-NEX Outdoor-Driving benchmark (all sources together, no per-source breakdown published).",
            "", _md_table(["source", "counts"] + splits + ["total"], rows), ""]


def render_card(name: str, manifest: dict, df: pd.DataFrame, scan: dict, plot_files: dict[str, str]) -> str:
    """The card text (front matter + Markdown body) of dataset ``name``."""
    sources = sorted(df["source"].unique())
    n = len(df)
    hours = float(df["duration_s"].sum()) / 3600.0
    synthetic = synthetic_sources(df)
    sub = manifest.get("subset") or {}
    split_info = manifest.get("split") or {}
    floor = split_info.get("test_floor")
    front = {
        "pretty_name": f"MD-NEX episodes: {name}",
        "license": "other",
        "license_name": "source-dataset-terms-non-commercial",
        "license_details": "Derived from " + ", ".join(TERMS[s][0] for s in sources if s in TERMS)
                           + "; use is bound by each source's terms (non-commercial).",
        "tags": ["autonomous-driving", "driving", "bird's-eye-view", "trajectory", "mdnex"]
                + [f"source:{s}" for s in sources],
        "task_categories": ["robotics"],
        "size_categories": [_size_category(n)],
        "source_datasets": [HF_SOURCE_IDS.get(s, s) for s in sources],
        "mdnex": {
            "format_version": manifest.get("format_version"),
            "package_version": manifest.get("package_version"),
            "created_by": manifest.get("created_by"),
            "fingerprint": manifest.get("fingerprint"),
            "split_assignment_sha256": manifest.get("split_assignment_sha256"),
            "episodes": n,
            "splits": manifest.get("splits"),
            "preset": sub.get("preset"),
            "linked": bool(manifest.get("links")),
            "synthetic_sources": synthetic,
        },
    }
    if sub.get("excluded_by_tag") is not None:
        front["mdnex"]["excluded_by_tag"] = dict(sub["excluded_by_tag"])
    if floor and floor.get("moved_episodes"):
        front["mdnex"]["split_deviation"] = (f"min_test_episodes={floor['min_test_episodes']}: "
                                             f"{floor['moved_episodes']} episodes in {len(floor['moved_groups'])} "
                                             f"logs moved train -> test")
    notices: list[str] = []
    if synthetic:
        notices += [f"**Synthetic data.** The {', '.join(synthetic)} episodes are procedurally generated by "
                    "`mdnex synth` and written in the genuine raw source formats; they are not real recordings.", ""]
    if manifest.get("links"):
        notices += ["**Linked dataset.** Episode folders are not copied: `mdnex.json` `links` points at the source "
                    "dataset roots, which must stay in place.", ""]

    creation: list[str] = []
    if manifest.get("split_assignment_sha256"):
        creation += [f"- Split assignment sha256: `{manifest['split_assignment_sha256']}`"]
    if manifest.get("counts", {}).get("failed_items"):
        creation += [f"- Failed work items during conversion: {manifest['counts']['failed_items']} (see `ledger/`)"]
    if sub:
        creation += [f"- Built from {len(sub.get('inputs', []))} input dataset(s), mode `{sub.get('mode')}`"
                     + (f", preset `{sub['preset']}`" if sub.get("preset") else "") + ":"]
        creation += [f"  - `{i['path']}` ({i['episodes']} episodes, format {i['format_version']}, "
                     f"fingerprint `{str(i['fingerprint'])[:16]}...`)" for i in sub.get("inputs", [])]
        sel = {k: v for k, v in (sub.get("selection") or {}).items() if v not in (None, (), [])}
        creation += [f"- Selection: `{json.dumps(sel, sort_keys=True)}`"]
        for tag, count in (sub.get("excluded_by_tag") or {}).items():
            creation += [f"- Excluded by tag `{tag}`: {count} episodes (left out before the split; see "
                         "`docs/subsets.md`)"]
        if sub.get("duplicates_dropped"):
            creation += [f"- Identical episodes present in several inputs kept once: {sub['duplicates_dropped']}"]
    if split_info:
        spec = split_info.get("spec", {})
        ratios = ", ".join(f"{k} {v:.4f}" for k, v in spec.get("ratios", {}).items())
        creation += [f"- Split: by `{spec.get('by')}` (a group never spans two splits), stratified by "
                     f"`{spec.get('stratify')}`, seed {spec.get('seed')}, ratios {ratios}"]

    deviation: list[str] = []
    if floor and floor.get("moved_episodes"):
        deviation += ["## Deviation from the target split", "",
                      f"The test split must hold at least {floor['min_test_episodes']} episodes "
                      f"(`min_test_episodes`); the proportional split gave {floor['test_before']}. Whole logs were "
                      f"moved from train to test until the floor was met: {floor['moved_episodes']} episodes in "
                      f"{len(floor['moved_groups'])} logs (test now {floor['test_after']}). Train is smaller and "
                      "test larger than the target proportions.", ""]
        deviation += [_md_table(["source", "log", "episodes"],
                                [[g["stratum"], g.get(spec.get("by", "log"), ""), g["episodes"]]
                                 for g in floor["moved_groups"][:40]])]
        if len(floor["moved_groups"]) > 40:
            deviation += [f"... and {len(floor['moved_groups']) - 40} more logs (see `mdnex.json` "
                          "`split.test_floor`)."]
        deviation += [""]

    splits = [s for s in C.SPLITS if s in set(df["split"])]
    ct = pd.crosstab(df["source"], df["split"]).reindex(index=sources, columns=splits, fill_value=0)
    counts_table = _md_table(["source"] + splits + ["total", "logs"],
                             [[s] + [int(ct.loc[s, c]) for c in splits]
                              + [int(ct.loc[s].sum()), int(df.loc[df.source == s, "log_id"].nunique())]
                              for s in sources]
                             + [["**all**"] + [int(ct[c].sum()) for c in splits] + [n, int(df["log_id"].nunique())]])
    loc = df.groupby(["location", "source"]).size().reset_index(name="episodes")

    scen = df["scenario"].astype(str) if "scenario" in df else pd.Series(C.SCENARIO_UNLABELLED, index=df.index)
    order = [v for v in C.SCENARIO_VALUES if v in set(scen)]
    sc = pd.crosstab(scen, df["split"]).reindex(index=order, columns=splits, fill_value=0)
    interactive = scen.isin(C.SCENARIO_TYPES)
    scenario_table = _md_table(["scenario"] + splits + ["total"],
                               [[v] + [int(sc.loc[v, c]) for c in splits] + [int(sc.loc[v].sum())] for v in order]
                               + [["**interactive**"] + [int((interactive & (df["split"] == c)).sum()) for c in splits]
                                  + [int(interactive.sum())]])

    rows = []
    for s in sources:
        d = df[df.source == s]
        for col, unit in (("duration_s", "s"), ("route_length_m", "m"), ("mean_speed_mps", "m/s"),
                          ("max_speed_mps", "m/s"), ("mean_abs_curvature_1pm", "1/m")):
            rows.append([s, f"{col} [{unit}]"] + _stats_row(d[col].to_numpy(float)))

    mods = ("has_camera", "has_can", "has_traffic_lights", "has_explanations")
    modalities_table = _md_table(["source", "episodes"] + list(mods),
                                 [[s, int((df.source == s).sum())]
                                  + [int(df.loc[df.source == s, m].fillna(False).sum()) for m in mods]
                                  for s in sources])

    lin = _lineage_summary(df)
    lrows = []
    for s in sources:
        for k in sorted(lin.get(s, {})):
            vals = lin[s][k]
            if len(vals) > 3:
                # per-episode values (ids, counts): the spread says more than a few samples
                text = f"varies per episode ({len(vals)} distinct values in {sum(vals.values())} episodes)"
            else:
                text = "; ".join(f"{v} ({c})" for v, c in vals.most_common())
            lrows.append([s, f"`{k}`", text])
    lineage: list[str] = []
    if lrows:
        lineage += ["Lineage recorded by the converters (value (episodes)):", "",
                    _md_table(["source", "lineage key", "values"], lrows), ""]

    class_tables: list[str] = []
    for s in sources:
        pairs = scan["classes"].get(s)
        if not pairs:
            class_tables += [f"- {s}: no agents in the scanned episodes", ""]
            continue
        class_tables += [f"### {s}", "", _md_table(["source_class", "agent_class", "tracks"],
                                                   [[sc, ac, c] for (sc, ac), c in sorted(pairs.items())]), ""]

    gaps: list[str] = []
    for s in sources:
        d = df[df.source == s]
        no_can, no_cam = int((~d["has_can"].fillna(False).astype(bool)).sum()), \
            int((~d["has_camera"].fillna(False).astype(bool)).sum())
        gaps += [f"- {s}: {no_can} of {len(d)} episodes without CAN; {no_cam} without a camera image; "
                 f"{int((~d['has_traffic_lights'].fillna(False).astype(bool)).sum())} without traffic-light states; "
                 f"{int((~d['has_explanations'].fillna(False).astype(bool)).sum())} without explanations."]
        g = scan["gaps"].get(s)
        if g and g["frames"]:
            gaps += [f"  - over {g['episodes']} scanned episodes: {g['pose_interpolated'] / g['frames']:.1%} of "
                     f"frames have interpolated poses, {g['can_interpolated'] / g['frames']:.1%} interpolated CAN, "
                     f"{g['frames_without_image'] / g['frames']:.1%} no matched image; "
                     + (f"{g['agent_rows_interpolated'] / g['agent_rows']:.1%} of agent rows interpolated"
                        if g["agent_rows"] else "no agent rows")]
    if scan["unreadable"]:
        gaps += [f"- {scan['unreadable']} scanned episodes could not be read (run `mdnex validate`)."]

    return _template("card.md").substitute(
        front_matter=yaml.safe_dump(front, sort_keys=False, allow_unicode=False).strip(),
        pretty_name=front["pretty_name"], episodes=n, frames=int(df["n_frames"].sum()), rate_hz=f"{1 / C.DT_S:g}",
        hours=f"{hours:.2f}", sources=", ".join(sources), format_version=manifest.get("format_version"),
        notices=_lines(notices), terms=_lines([f"- {TERMS[s][0]}: {TERMS[s][1]}." for s in sources if s in TERMS]),
        created_by=manifest.get("created_by"), package_version=manifest.get("package_version"),
        card_version=__version__, fingerprint=manifest.get("fingerprint"), creation_details=_lines(creation),
        deviation=_lines(deviation), counts_table=counts_table,
        composition=_lines(_composition_section(sub.get("preset") if sub else None, df, sources)),
        locations_table=_md_table(["location", "source", "episodes"], loc.values.tolist()),
        plot_sources=plot_files["sources"], scenario_table=scenario_table,
        distributions_table=_md_table(["source", "statistic", "min", "median", "mean", "max"], rows),
        plot_speed=plot_files["speed"], plot_route_length=plot_files["route_length"],
        plot_curvature=plot_files["curvature"], modalities_table=modalities_table,
        waypoint_spacing_m=f"{C.WAYPOINT_SPACING_M:g}", waypoint_min_ahead_m=f"{C.WAYPOINT_MIN_AHEAD_M:g}",
        lineage=_lines(lineage), scan_per_source=SCAN_PER_SOURCE, agent_classes=", ".join(C.AGENT_CLASSES),
        class_tables=_lines(class_tables), leakage=_lines(_leakage_section(scan.get("leakage", []))),
        gaps="\n".join(gaps))


def _empty_card(name: str, manifest: dict) -> str:
    front = {"pretty_name": f"MD-NEX episodes: {name}", "license": "other",
             "mdnex": {"format_version": manifest.get("format_version"), "created_by": manifest.get("created_by"),
                       "episodes": 0}}
    return _template("card_empty.md").substitute(front_matter=yaml.safe_dump(front, sort_keys=False).strip(),
                                                 pretty_name=front["pretty_name"],
                                                 failed=manifest.get("counts", {}).get("failed_items", 0))


def write_data_card(dataset_root, name: str | None = None) -> Path:
    """Write ``README.md`` and the card plots into ``dataset_root``. Returns the card path.

    ``name`` is the dataset's display name (default: the folder name).
    """
    root = Path(dataset_root)
    ds = Dataset(root)
    df = ds.episodes
    name = name or root.name
    if df.empty:
        text = _empty_card(name, ds.manifest)
    else:
        scan = _scan(ds, df)
        scan["leakage"] = _leakage_rows(ds, df)
        text = render_card(name, ds.manifest, df, scan, _plots(root, df))
    out = root / paths.DATA_CARD
    write_bytes_atomic(out, text.encode())
    return out
