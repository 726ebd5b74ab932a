"""Data cards: HF front matter, counts, class table, gaps, OpenCV plots."""

from __future__ import annotations

import cv2
import numpy as np
import yaml
from test_subset_data import make_dataset

import mdnex
from mdnex.subset.card import PLOTS, write_data_card
from mdnex.subset.presets import build_preset


def front_matter(text: str) -> dict:
    assert text.startswith("---\n")
    head = text.split("\n---\n", 1)[0][4:]
    return yaml.safe_load(head)


def test_card_of_a_converted_dataset(tmp_path):
    root = make_dataset(tmp_path / "ds", {"nuscenes": 2, "waymo": 2}, windows_per_log=2)
    card = write_data_card(root)
    text = card.read_text()
    fm = front_matter(text)
    ds = mdnex.open_dataset(root)
    assert fm["license"] == "other"
    assert fm["mdnex"]["fingerprint"] == ds.fingerprint
    assert fm["mdnex"]["format_version"] == ds.manifest["format_version"]
    assert fm["mdnex"]["episodes"] == 8 and fm["size_categories"] == ["n<1K"]
    assert set(fm["source_datasets"]) == {"nuscenes", "waymo-open-dataset"}
    assert "nuScenes Terms of Use" in text and "Waymo Open Dataset terms" in text
    assert "| nuscenes.car | vehicle | 4 |" in text                     # class table from the agents tables
    assert "4 of 4 episodes without CAN" in text                           # waymo: no CAN
    assert "80.0% of agent rows interpolated" in text
    assert "inverse-rollout-model" in text                                 # lineage summary
    for name in PLOTS.values():
        img = cv2.imread(str(root / name))
        assert img is not None and img.shape == (420, 720, 3)
        assert (img < 250).any()                                           # something was drawn
        assert f"]({name})" in text


def test_card_is_deterministic(tmp_path):
    root = make_dataset(tmp_path / "ds", {"nuscenes": 1, "waymo": 1}, windows_per_log=2)
    a = write_data_card(root).read_bytes()
    pa = (root / PLOTS["speed"]).read_bytes()
    b = write_data_card(root).read_bytes()
    assert a == b and pa == (root / PLOTS["speed"]).read_bytes()


def test_preset_card_records_split_and_deviation(tmp_path):
    src = make_dataset(tmp_path / "src", {"nuscenes": 6, "waymo": 4, "bddx": 1}, windows_per_log=2)
    out = tmp_path / "nw"
    build_preset([src], out, min_test_episodes=8)
    text = (out / "README.md").read_text()
    fm = front_matter(text)
    assert fm["mdnex"]["preset"] == "md-nex-outdoor-nw"
    assert "split_deviation" in fm["mdnex"] and fm["mdnex"]["linked"] is True
    assert fm["pretty_name"].endswith("nw")                                # not the temporary folder name
    assert "bddx" not in fm["source_datasets"] and "bdd-x" not in fm["source_datasets"]
    m = mdnex.open_dataset(out).manifest
    assert f"test now {m['splits']['test']}" in text
    assert "## Leakage checks" in text and "| train vs test | 0 | 0 | 0 (0 of " in text
    counts_line = [l for l in text.splitlines() if l.startswith("| **all** |")][0]
    assert str(m["counts"]["episodes"]) in counts_line
    img = cv2.imread(str(out / PLOTS["sources"]))
    assert img is not None and np.unique(img.reshape(-1, 3), axis=0).shape[0] > 3   # several colours: splits


def test_synthetic_sources_are_flagged(tmp_path):
    import pandas as pd

    from mdnex.subset.card import synthetic_sources

    raw = tmp_path / "raw"
    (raw / "waymo" / "scenario").mkdir(parents=True)
    (raw / "synth.json").write_text("{}")
    df = pd.DataFrame({
        "source": ["nuscenes", "waymo", "waymo", "scenarionet"],
        "source_dataset": ["v1.0-synth", "womd-scenario", "womd-scenario", "sn"],
        "tags": [[], [], [], ["synthetic"]],
        "source_files": [["v1.0-synth/scene.json"], [str(raw / "waymo" / "scenario" / "a.tfrecord")],
                         [str(tmp_path / "elsewhere.tfrecord")], []],
    })
    assert synthetic_sources(df) == ["nuscenes", "scenarionet", "waymo"]
    assert synthetic_sources(df.iloc[2:3]) == []
