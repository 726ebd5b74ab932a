"""Deterministic, log-grouped, source-stratified splits and the test floor."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mdnex.errors import MdnexError
from mdnex.subset.presets import MDNEX_OUTDOOR_COUNTS
from mdnex.subset.select import Selection, select
from mdnex.subset.split import SplitSpec, assign_splits, parse_ratios


def table(n=3000, n_logs=400, seed=0):
    rng = np.random.default_rng(seed)
    logs = rng.integers(0, n_logs, n)
    return pd.DataFrame({"episode_id": [f"e{i:05d}" for i in range(n)], "log_id": [f"L{l}" for l in logs],
                         "source": np.where(logs < n_logs * 0.6, "nuscenes", "waymo"),
                         "split": "unassigned"})


def test_whole_logs_and_proportions():
    df = table()
    res = assign_splits(df, SplitSpec(parse_ratios("train=0.825,val=0.125,test=0.05"), seed=7))
    df["split"] = res.split
    assert df.groupby("log_id")["split"].nunique().max() == 1
    for _src, g in df.groupby("source"):
        share = g["split"].value_counts(normalize=True)
        assert abs(share["train"] - 0.825) < 0.03 and abs(share["val"] - 0.125) < 0.03
        assert abs(share["test"] - 0.05) < 0.02
    assert sum(res.report["counts"].values()) == len(df)


def test_deterministic_and_order_independent():
    df = table()
    spec = SplitSpec(parse_ratios("train=8,val=1,test=1"), seed=3)
    a = pd.Series(assign_splits(df, spec).split, index=df["episode_id"])
    shuffled = df.sample(frac=1.0, random_state=1).reset_index(drop=True)
    b = pd.Series(assign_splits(shuffled, spec).split, index=shuffled["episode_id"])
    assert a.sort_index().equals(b.sort_index())
    c = pd.Series(assign_splits(df, SplitSpec(spec.ratios, seed=4)).split, index=df["episode_id"])
    assert not a.equals(c)


def test_mdnex_counts_as_ratios():
    spec = SplitSpec(MDNEX_OUTDOOR_COUNTS)
    assert spec.fractions["train"] == pytest.approx(10200 / 12346)
    assert spec.fractions["test"] == pytest.approx(600 / 12346)


def test_test_floor_moves_whole_logs_and_is_recorded():
    df = table(n=400, n_logs=80, seed=2)
    plain = assign_splits(df, SplitSpec(MDNEX_OUTDOOR_COUNTS, seed=0))
    res = assign_splits(df, SplitSpec(MDNEX_OUTDOOR_COUNTS, seed=0, min_test_episodes=50))
    floor = res.report["test_floor"]
    assert floor["test_before"] == int((plain.split == "test").sum()) < 50
    assert floor["test_after"] == int((res.split == "test").sum()) >= 50
    changed = plain.split != res.split
    # only train -> test moves, by whole logs, and exactly those listed
    assert set(plain.split[changed]) == {"train"} and set(res.split[changed]) == {"test"}
    moved_logs = {g["log"] for g in floor["moved_groups"]}
    assert set(df.loc[changed, "log_id"]) == moved_logs
    assert floor["moved_episodes"] == int(changed.sum())
    assert {g["stratum"] for g in floor["moved_groups"]} == {"nuscenes", "waymo"}   # round-robin over sources
    d = df.assign(split=res.split)
    assert d.groupby("log_id")["split"].nunique().max() == 1


def test_floor_that_cannot_be_met():
    df = table(n=20, n_logs=5)
    with pytest.raises(MdnexError, match="fewer than the floor"):
        assign_splits(df, SplitSpec(MDNEX_OUTDOOR_COUNTS, min_test_episodes=100))


@pytest.mark.parametrize("text, words", [
    ("train=0.8,val", "expected name=number"),
    ("train=0.8,train=0.2", "named twice"),
    ("train=0.8,holdout=0.2", "unknown split 'holdout'"),
    ("train=-1,test=2", "non-negative"),
    ("train=0,test=0", "sum to zero"),
])
def test_bad_ratios(text, words):
    with pytest.raises(MdnexError, match=words):
        SplitSpec(parse_ratios(text))


def test_selection_limit_fraction_seeded():
    df = table(n=500)
    a = select(df, Selection(fraction=0.1, seed=5))
    assert len(a) == 50
    b = select(df.iloc[::-1], Selection(fraction=0.1, seed=5))
    assert set(a["episode_id"]) == set(b["episode_id"])
    assert len(select(df, Selection(limit=7, sources=("waymo",)))) == 7
    with pytest.raises(MdnexError, match="no episode matches"):
        select(df, Selection(sources=("bddx",)))
    with pytest.raises(MdnexError, match="unknown source 'kitti'"):
        Selection(sources=("kitti",))
