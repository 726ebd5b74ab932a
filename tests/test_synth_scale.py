"""``mdnex synth --scale``: tables at v1.0-trainval rates without blobs, and the converters reading them."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import pytest

from mdnex.synth.scale import ANNOTATION_RANGE_M, CAMERAS, RADARS, per_scene_rates, synthesize_scale

N = 2


@pytest.fixture(scope="module")
def trainval(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scale")
    synthesize_scale(out, "trainval", N, seed=0)
    return out


def _table(out: Path, name: str) -> list[dict]:
    return json.loads((out / "nuscenes" / "v1.0-synth" / f"{name}.json").read_text())


def test_rows_per_scene_match_trainval_rates(trainval):
    rates = per_scene_rates(20.0)
    assert rates["sample_data"] == 6 * 240 + 5 * 260 + 400   # 3,140 a 20 s scene, 2.67 M for 850 scenes
    for name in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor"):
        assert len(_table(trainval, name)) == N * rates[name], name
    sensors = {s["token"]: s["channel"] for s in _table(trainval, "sensor")}
    assert sorted(sensors.values()) == sorted(["CAM_FRONT", "LIDAR_TOP", *CAMERAS, *RADARS])
    cs = {c["token"]: sensors[c["sensor_token"]] for c in _table(trainval, "calibrated_sensor")}
    samples = {s["token"]: s for s in _table(trainval, "sample")}
    per = Counter(cs[r["calibrated_sensor_token"]] for r in _table(trainval, "sample_data"))
    for ch, n in per.items():
        hz = 20 if ch == "LIDAR_TOP" else 13 if ch.startswith("RADAR") else 12
        assert n == N * 20 * hz, ch
    # every sample has exactly one keyframe of each of the 12 channels (the devkit's sample["data"])
    keys = defaultdict(Counter)
    for r in _table(trainval, "sample_data"):
        assert r["sample_token"] in samples
        if r["is_key_frame"]:
            keys[r["sample_token"]][cs[r["calibrated_sensor_token"]]] += 1
    assert len(keys) == len(samples) and all(set(c.values()) == {1} and len(c) == 12 for c in keys.values())
    # LIDAR_TOP keyframes are at the sample times
    lidar = {r["sample_token"]: r["timestamp"] for r in _table(trainval, "sample_data")
             if r["is_key_frame"] and cs[r["calibrated_sensor_token"]] == "LIDAR_TOP"}
    assert all(lidar[t] == s["timestamp"] for t, s in samples.items())
    # annotations at about the trainval rate (1.17 M boxes / 34,149 samples = 34 per sample)
    n_ann = len(_table(trainval, "sample_annotation"))
    assert n_ann / len(samples) > 20
    meta = json.loads((trainval / "synth.json").read_text())
    assert meta["scale"]["mode"] == "trainval" and meta["scale"]["images"] is False
    assert meta["scale"]["annotation_range_m"] == ANNOTATION_RANGE_M
    assert meta["nuscenes"]["rows"]["sample_data"] == N * rates["sample_data"]


def test_chains_poses_and_missing_blobs(trainval):
    sd = _table(trainval, "sample_data")
    by_tok = {r["token"]: r for r in sd}
    assert len(by_tok) == len(sd)
    poses = {p["token"]: p for p in _table(trainval, "ego_pose")}
    assert len(poses) == len(sd) and all(poses[r["ego_pose_token"]]["timestamp"] == r["timestamp"] for r in sd)
    heads = [r for r in sd if r["prev"] == ""]
    assert len(heads) == 12 * N
    seen = 0
    for h in heads:   # each channel of each scene is one prev/next chain in time order
        r, n = h, 1
        while r["next"]:
            nxt = by_tok[r["next"]]
            assert nxt["prev"] == r["token"] and nxt["timestamp"] > r["timestamp"]
            assert nxt["calibrated_sensor_token"] == r["calibrated_sensor_token"]
            r, n = nxt, n + 1
        seen += n
    assert seen == len(sd)
    root = trainval / "nuscenes"
    existing = [r for r in sd if (root / r["filename"]).exists()]
    assert existing and all("LIDAR_TOP" in r["filename"] and r["is_key_frame"] for r in existing)
    assert not any(r["filename"].endswith(".jpg") for r in existing)


def test_converter_reads_the_scale_dataroot(trainval, tmp_path):
    import pandas as pd

    from mdnex.converters.nuscenes import convert_nuscenes

    s = convert_nuscenes(trainval / "nuscenes", "v1.0-synth", tmp_path / "ds")
    assert s.converted == N and not s.failed
    ep = pd.read_parquet(tmp_path / "ds" / "episodes.parquet")
    assert len(ep) == N and all("missing_images" in t for t in ep.tags) and not ep.has_camera.any()


def test_womd_mode_writes_scenarios_only(tmp_path):
    from mdnex.converters.waymo.convert import convert_waymo

    out = tmp_path / "raw"
    synthesize_scale(out, "womd", 3, seed=0)
    assert sorted(p.name for p in (out / "waymo").iterdir()) == ["explanations.jsonl", "scenario",
                                                                 "scenario_tags.jsonl"]
    assert [p.name for p in (out / "waymo" / "scenario").iterdir()] == ["training.tfrecord-00000-of-00001"]
    meta = json.loads((out / "synth.json").read_text())
    assert meta["scale"]["mode"] == "womd" and meta["waymo"]["scenarios"] == 3 and len(meta["render"]) == 3
    s = convert_waymo([str(out / "waymo" / "scenario")], tmp_path / "ds")
    assert s.converted == 3 and not s.failed
