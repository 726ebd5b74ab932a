"""mdnex subset / split: merge, link, copy, presets, refusals, CLI errors as one line."""

from __future__ import annotations

import json
import os

import pytest
from click.testing import CliRunner
from test_subset_data import make_dataset

import mdnex
from mdnex.cli import main
from mdnex.errors import MdnexError
from mdnex.io.validate import validate_dataset
from mdnex.subset.build import make_subset
from mdnex.subset.presets import build_preset
from mdnex.subset.select import Selection


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    base = tmp_path_factory.mktemp("sub")
    a = make_dataset(base / "a", {"nuscenes": 5, "waymo": 4, "bddx": 2}, windows_per_log=3, seed=1)
    b = make_dataset(base / "b", {"nuscenes": 3}, windows_per_log=2, seed=2, prefix="b-")
    return base, a, b


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_link_subset_with_where(two, tmp_path):
    base, a, _ = two
    out = tmp_path / "rain"
    r = run("subset", "--from", a, "--to", out, "--where", "'rain' in tags and route_length > 5")
    assert r.exit_code == 0, r.output
    ds = mdnex.open_dataset(out)
    src = mdnex.open_dataset(a).episodes
    want = src[src["tags"].map(lambda t: "rain" in list(t)) & (src["route_length_m"] > 5)]
    assert sorted(ds.episodes["episode_id"]) == sorted(want["episode_id"])
    assert not (out / "episodes").exists()                      # nothing copied
    links = ds.manifest["links"]
    assert set(links) == set(want["episode_id"]) and not os.path.isabs(next(iter(links.values())))
    eid = ds.episodes["episode_id"].iloc[0]
    assert ds.episode(eid).frames().shape[0] == ds.episode(eid).meta["n_frames"]
    assert validate_dataset(out) == []
    assert (out / "README.md").exists()


def test_copy_merge_is_hard_linked_and_valid(two, tmp_path):
    base, a, b = two
    out = tmp_path / "merged"
    m = make_subset([a, b], out, Selection(sources=("nuscenes",)), mode="copy")
    assert m["sources"] == {"nuscenes": 5 * 3 + 3 * 2}
    assert "links" not in m
    eid = "b-nuscenes-log000-w0"
    f = out / "episodes" / eid / "frames.parquet"
    assert f.stat().st_ino == (b / "episodes" / eid / "frames.parquet").stat().st_ino
    assert validate_dataset(out) == []
    assert len(m["subset"]["inputs"]) == 2


def test_split_links_by_log_and_keeps_fingerprints(two, tmp_path):
    base, a, _ = two
    out = tmp_path / "split"
    r = run("split", a, "--to", out, "--ratios", "train=0.6,val=0.2,test=0.2", "--seed", "3")
    assert r.exit_code == 0, r.output
    ds = mdnex.open_dataset(out)
    e = ds.episodes
    assert e.groupby("log_id")["split"].nunique().max() == 1
    assert set(e["split"]) == {"train", "val", "test"}
    src = mdnex.open_dataset(a)
    assert ds.fingerprint == src.fingerprint                   # same content, new assignment
    assert ds.manifest["split_assignment_sha256"] != src.manifest.get("split_assignment_sha256")
    assert validate_dataset(out) == []
    # a second identical run gives the identical assignment
    out2 = tmp_path / "split2"
    run("split", a, "--to", out2, "--ratios", "train=0.6,val=0.2,test=0.2", "--seed", "3")
    assert mdnex.open_dataset(out2).manifest["split_assignment_sha256"] == ds.manifest["split_assignment_sha256"]
    # linking a linked dataset resolves to the real episode folders, with the new splits kept
    out3 = tmp_path / "split-test"
    run("subset", "--from", out, "--to", out3, "--split", "test")
    d3 = mdnex.open_dataset(out3)
    assert set(d3.episodes["split"]) == {"test"}
    assert all(v.endswith("a") for v in d3.manifest["links"].values())
    assert validate_dataset(out3) == []


def test_preset_with_test_floor(two, tmp_path):
    base, a, _ = two
    out = tmp_path / "nw"
    m = build_preset([a], out, min_test_episodes=9, seed=0)
    assert set(m["sources"]) == {"nuscenes", "waymo"}           # no BDD-X
    floor = m["split"]["test_floor"]
    assert m["splits"]["test"] >= 9 and floor["test_after"] == m["splits"]["test"]
    assert floor["moved_episodes"] > 0
    card = (out / "README.md").read_text()
    assert "Deviation from the target split" in card and "min_test_episodes" in card
    ds = mdnex.open_dataset(out)
    assert ds.episodes.groupby("log_id")["split"].nunique().max() == 1


def test_refusals(two, tmp_path):
    base, a, b = two
    with pytest.raises(MdnexError, match="no episode matches"):
        make_subset([a], tmp_path / "none", Selection(where="route_length > 1e6"))
    assert not (tmp_path / "none").exists()
    out = tmp_path / "once"
    make_subset([a], out, Selection(sources=("waymo",)))
    with pytest.raises(MdnexError, match="exists and is not empty"):
        make_subset([a], out, Selection(sources=("waymo",)))
    make_subset([a], out, Selection(sources=("bddx",)), overwrite=True)
    assert mdnex.open_dataset(out).manifest["sources"] == {"bddx": 6}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_version_mismatch_names_both(two, tmp_path):
    base, a, _ = two
    import shutil
    newer = tmp_path / "newer"
    shutil.copytree(a, newer)
    mf = json.loads((newer / "mdnex.json").read_text())
    mf["format_version"] = "2.0.0"
    (newer / "mdnex.json").write_text(json.dumps(mf))
    with pytest.raises(MdnexError) as ei:
        make_subset([a, newer], tmp_path / "x", Selection())
    from mdnex import constants as C

    assert "2.0.0" in str(ei.value) and C.FORMAT_VERSION in str(ei.value)


def test_conflicting_duplicate_ids(two, tmp_path):
    base, a, _ = two
    c = make_dataset(tmp_path / "c", {"nuscenes": 1}, windows_per_log=1, seed=99)   # same ids, other content
    with pytest.raises(MdnexError, match="different content"):
        make_subset([a, c], tmp_path / "x", Selection())
    m = make_subset([a, a], tmp_path / "dedup", Selection())   # identical duplicates are kept once
    assert m["subset"]["duplicates_dropped"] == m["counts"]["episodes"]


@pytest.mark.parametrize("args, words", [
    (["--where", "has_camera and route_len > 30"], "at position 16: has_camera and ^route_len > 30"),
    (["--where", "has_camera"], "no episode matches"),
    (["--sources", "kitti"], "unknown source 'kitti'"),
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--fraction", "1.5"], "must be in (0, 1]"),
])
def test_cli_errors_are_one_line(two, tmp_path, args, words):
    base, a, _ = two
    r = CliRunner().invoke(main, ["subset", "--from", str(a), "--to", str(tmp_path / "o")] + args)
    assert r.exit_code != 0
    lines = [l for l in r.output.splitlines() if l.strip()]
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in r.output


def test_cli_missing_input(tmp_path):
    r = CliRunner().invoke(main, ["subset", "--from", str(tmp_path / "nope"), "--to", str(tmp_path / "o")])
    assert r.exit_code != 0 and "missing manifest" in r.output and len(r.output.strip().splitlines()) == 1


def test_reuse_keeps_an_identical_build(two, tmp_path):
    base, a, _ = two
    out = tmp_path / "nw"
    m1 = build_preset([a], out, min_test_episodes=6, reuse=True)
    stamp = (out / "mdnex.json").stat().st_mtime_ns
    m2 = build_preset([a], out, min_test_episodes=6, reuse=True)
    assert m2 == m1 and (out / "mdnex.json").stat().st_mtime_ns == stamp
    with pytest.raises(MdnexError, match="exists and is not empty"):      # another recipe: not reused
        build_preset([a], out, min_test_episodes=9, reuse=True)
    m3 = build_preset([a], out, min_test_episodes=9, reuse=True, overwrite=True)
    assert m3["subset"]["recipe_sha256"] != m1["subset"]["recipe_sha256"]


def test_failure_leaves_nothing_behind(two, tmp_path):
    base, a, _ = two
    import shutil
    broken = tmp_path / "broken"
    shutil.copytree(a, broken)
    (broken / "episodes" / "waymo-log001-w1" / "meta.json").unlink()
    out = tmp_path / "out"
    with pytest.raises(MdnexError, match="waymo-log001-w1"):
        make_subset([broken], out, Selection(sources=("waymo",)), mode="copy")
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["broken"]


def test_dry_run_writes_nothing(two, tmp_path):
    base, a, _ = two
    r = run("subset", "--from", a, "--dry-run", "--preset", "md-nex-outdoor-nw")
    assert r.exit_code == 0, r.output
    assert r.output.strip().splitlines()[-1].startswith("27 episodes would be selected (9 logs)")
    assert "bddx" not in r.output
    r = run("subset", "--from", a)
    assert r.exit_code != 0 and "an output folder is required" in r.output
