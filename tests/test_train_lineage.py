"""Training lineage: a checkpoint names what it was trained on; fractions subsample whole logs."""

from __future__ import annotations

import pytest
from episode_factory import make_episode

import mdnex
from mdnex.io.training_lineage import ids_digest, train_overlap, training_lineage
from mdnex.io.writer import DatasetWriter
from mdnex.train.data import select_episodes


@pytest.fixture(scope="module")
def two_window_logs(tmp_path_factory):
    """Eight episodes from four logs, two windows each (``log-0`` .. ``log-3``)."""
    root = tmp_path_factory.mktemp("lineage") / "ds"
    w = DatasetWriter(root, command="test")
    for i in range(8):
        w.write_item(f"item-{i}", [make_episode(f"ep-{i:04d}", n=30, seed=i // 2, camera=False)])
    w.finalize()
    return mdnex.open_dataset(root)


def test_a_fraction_keeps_whole_logs(two_window_logs):
    ds = two_window_logs
    log_of = ds.episodes.set_index("episode_id")["log_id"]
    for seed in range(5):
        ids = select_episodes(ds, None, 0.5, seed)
        logs = set(log_of[ids])
        assert len(logs) == 2
        assert sorted(ids) == sorted(e for e in ds.episode_ids() if log_of[e] in logs)  # no log half-used


def test_lineage_names_the_training_set_and_overlap_is_by_log(two_window_logs):
    ds = two_window_logs
    lin = training_lineage(ds, ["ep-0000", "ep-0002"])
    assert lin["dataset_fingerprint"] == ds.fingerprint
    assert lin["train_episode_ids"] == ["ep-0000", "ep-0002"]
    assert lin["train_episode_ids_sha256"] == ids_digest(["ep-0002", "ep-0000"])
    assert lin["train_log_ids"] == ["log-0", "log-1"]
    # ep-0001 and ep-0003 are other windows of the trained logs: they overlap too
    assert train_overlap(lin, ds, ds.episode_ids()) == ["ep-0000", "ep-0001", "ep-0002", "ep-0003"]
    assert train_overlap(lin, ds, ["ep-0004", "ep-0007"]) == []
    assert train_overlap({"dataset_fingerprint": "x"}, ds, ds.episode_ids()) == []  # no ids recorded
