"""check-overlap: leakage by log id, by fingerprint, by geography; exit codes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from test_subset_data import make_dataset

import mdnex
from mdnex.cli import main
from mdnex.subset.overlap import OverlapOptions, _box_pairs, check_overlap


@pytest.fixture(scope="module")
def dsets(tmp_path_factory):
    base = tmp_path_factory.mktemp("ov")
    a = make_dataset(base / "a", {"nuscenes": 3, "waymo": 2}, windows_per_log=2, seed=1)
    # other logs on the same ground as a's nuScenes logs (same locations, same coordinates)
    b = make_dataset(base / "b", {"nuscenes": 3, "waymo": 2}, windows_per_log=1, seed=5, prefix="b-")
    return base, a, b


def test_disjoint_split_has_no_overlap(dsets, tmp_path):
    base, a, _ = dsets
    out = tmp_path / "s"
    CliRunner().invoke(main, ["split", str(a), "--to", str(out), "--ratios", "train=0.5,test=0.5"])
    r = CliRunner().invoke(main, ["check-overlap", str(out), str(out), "--split-a", "train", "--split-b", "test"])
    assert r.exit_code == 0, r.output
    assert r.output.strip().endswith("no overlap")


def test_same_dataset_overlaps_by_log_and_fingerprint(dsets):
    base, a, _ = dsets
    r = CliRunner().invoke(main, ["check-overlap", str(a), str(a), "--json"])
    assert r.exit_code == 1
    rep = json.loads(r.output)
    assert len(rep["shared_logs"]) == 5 and len(rep["shared_fingerprints"]) == 10
    assert rep["shared_ground"] == []            # same-log pairs are reported by the log check only


def test_geography_only_for_shared_frame_sources(dsets):
    base, a, b = dsets
    ea, eb = mdnex.open_dataset(a).episodes, mdnex.open_dataset(b).episodes
    rep = check_overlap(ea, eb)
    assert rep["overlap"] and not rep["shared_logs"] and not rep["shared_fingerprints"]
    pairs = {(p["episode_a"], p["episode_b"]) for p in rep["shared_ground"]}
    assert ("nuscenes-log000-w0", "b-nuscenes-log000-w0") in pairs
    assert all(p["source"] == "nuscenes" for p in rep["shared_ground"])
    assert rep["geography"]["skipped_episodes"]["a"] == {"waymo": 4}
    # with waymo declared as a shared frame, the waymo boxes are compared too
    rep2 = check_overlap(ea, eb, OverlapOptions(geo_sources=("nuscenes", "waymo")))
    assert any(p["source"] == "waymo" for p in rep2["shared_ground"])
    # without the geography check nothing leaks
    assert not check_overlap(ea, eb, OverlapOptions(checks=("log", "fingerprint")))["overlap"]
    r = CliRunner().invoke(main, ["check-overlap", str(a), str(b)])
    assert r.exit_code == 1 and "overlapping ground" in r.output and "OVERLAP FOUND" in r.output


def test_box_pairs_matches_brute_force():
    rng = np.random.default_rng(0)
    lo = rng.uniform(0, 100, (300, 2))
    ea = np.hstack([lo, lo + rng.uniform(0, 10, (300, 2))])
    lo = rng.uniform(0, 100, (250, 2))
    eb = np.hstack([lo, lo + rng.uniform(0, 10, (250, 2))])
    i, j, area = _box_pairs(ea, eb, 1.0)
    got = set(zip(i.tolist(), j.tolist()))
    want = set()
    for p in range(len(ea)):
        for q in range(len(eb)):
            w = min(ea[p, 2], eb[q, 2]) - max(ea[p, 0], eb[q, 0])
            h = min(ea[p, 3], eb[q, 3]) - max(ea[p, 1], eb[q, 1])
            if w >= 0 and h >= 0 and w * h >= 1.0:
                want.add((p, q))
    assert got == want and len(got) > 0


def test_bad_check_name_is_one_line(dsets):
    base, a, _ = dsets
    r = CliRunner().invoke(main, ["check-overlap", str(a), str(a), "--checks", "log,colour"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and "colour" in r.output


def test_path_buffer_refines_box_overlaps():
    import pandas as pd

    # two L-shaped drives whose boxes intersect though the paths stay 40 m apart, and one real crossing
    paths = {"a1": np.array([[0, 0], [100, 0], [100, 100]], float),
             "b1": np.array([[0, 40], [60, 40], [60, 100]], float),
             "b2": np.array([[50, -20], [50, 20]], float)}

    def row(eid, log):
        xy = paths[eid]
        return {"episode_id": eid, "source": "nuscenes", "log_id": log, "location": "boston-seaport",
                "fingerprint": eid, "global_min_x_m": xy[:, 0].min(), "global_min_y_m": xy[:, 1].min(),
                "global_max_x_m": xy[:, 0].max(), "global_max_y_m": xy[:, 1].max()}

    a = pd.DataFrame([row("a1", "L1")])
    b = pd.DataFrame([row("b1", "L2"), row("b2", "L3")])
    boxes = check_overlap(a, b)
    assert {p["episode_b"] for p in boxes["shared_ground"]} == {"b1", "b2"}
    load = paths.__getitem__
    refined = check_overlap(a, b, OverlapOptions(path_buffer_m=10.0), load, load)
    assert [(p["episode_b"], p["path_distance_m"]) for p in refined["shared_ground"]] == [("b2", 0.0)]
    assert refined["geography"]["box_pairs"] == 2
    wide = check_overlap(a, b, OverlapOptions(path_buffer_m=45.0), load, load)
    assert {p["episode_b"] for p in wide["shared_ground"]} == {"b1", "b2"}


def test_cli_path_buffer(dsets):
    base, a, b = dsets
    r = CliRunner().invoke(main, ["check-overlap", str(a), str(b), "--path-buffer-m", "5", "--json"])
    rep = json.loads(r.output)
    assert r.exit_code == (1 if rep["shared_ground"] else 0)
    assert rep["geography"]["path_buffer_m"] == 5.0
    assert all(p["path_distance_m"] <= 5.0 for p in rep["shared_ground"])
