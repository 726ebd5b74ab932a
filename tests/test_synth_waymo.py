"""The synthetic Waymo files: WOMD Scenario shards and perception Frame segments, read back with the protos."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mdnex.io import waymo_protos as wp
from mdnex.io.tfrecord import read_records
from mdnex.synth.run import SynthConfig, synthesize


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth_waymo")
    synthesize(out, SynthConfig(scenes=1, seed=2, formats=("waymo",)))
    return out / "waymo"


def _scenarios(root: Path) -> list:
    out = []
    for f in sorted((root / "scenario").iterdir()):
        for rec in read_records(f):
            out.append(wp.Scenario.FromString(rec))
    return out


def test_scenario_structure(root):
    scs = _scenarios(root)
    assert len(scs) == 1
    sc = scs[0]
    assert len(sc.timestamps_seconds) == 91 and sc.current_time_index == 10
    assert np.allclose(np.diff(sc.timestamps_seconds), 0.1)
    assert len(sc.scenario_id) == 16
    sdc = sc.tracks[sc.sdc_track_index]
    assert sdc.object_type == wp.Track.TYPE_VEHICLE and all(s.valid for s in sdc.states)
    assert abs(sdc.states[0].length - 5.286) < 1e-3
    assert all(len(t.states) == 91 for t in sc.tracks)
    assert len({t.id for t in sc.tracks}) == len(sc.tracks)
    types = {t.object_type for t in sc.tracks}
    assert wp.Track.TYPE_PEDESTRIAN in types
    # velocities agree with the positions they came from
    xs = np.array([s.center_x for s in sdc.states])
    vx = np.array([s.velocity_x for s in sdc.states])
    assert np.abs(np.diff(xs) / 0.1 - 0.5 * (vx[1:] + vx[:-1])).max() < 0.5
    for tp in sc.tracks_to_predict:
        assert 0 <= tp.track_index < len(sc.tracks)
    kinds = {f.WhichOneof("feature_data") for f in sc.map_features}
    assert {"lane", "road_line", "road_edge", "crosswalk"} <= kinds
    lanes = {f.id: f.lane for f in sc.map_features if f.HasField("lane")}
    assert any(l.entry_lanes and l.exit_lanes for l in lanes.values())
    assert any(l.left_neighbors or l.right_neighbors for l in lanes.values())
    assert all(l.speed_limit_mph > 0 and len(l.polyline) >= 2 for l in lanes.values())
    lines = {f.id for f in sc.map_features if f.HasField("road_line")}
    for l in lanes.values():
        for b in list(l.left_boundaries) + list(l.right_boundaries):
            assert b.lane_end_index < len(l.polyline)
            assert b.boundary_feature_id in lines or not lines
    assert len(sc.dynamic_map_states) == 91
    states = {ls.state for d in sc.dynamic_map_states for ls in d.lane_states}
    assert states and states <= set(range(1, 7))
    controlled = {ls.lane for d in sc.dynamic_map_states for ls in d.lane_states}
    assert controlled & set(lanes)


def test_perception_segment(root):
    files = sorted((root / "perception").iterdir())
    assert len(files) == 1 and files[0].name.startswith("segment-")
    frames = [wp.Frame.FromString(r) for r in read_records(files[0])]
    assert len(frames) == 200
    ts = np.array([f.timestamp_micros for f in frames])
    assert np.allclose(np.diff(ts), 100_000, atol=2)
    f0 = frames[0]
    assert f0.map_features and not frames[1].map_features
    assert f0.context.stats.time_of_day in ("Day", "Dawn/Dusk", "Night")
    assert f0.context.stats.weather in ("sunny", "rain") and f0.context.stats.location.startswith("location_")
    cal = f0.context.camera_calibrations[0]
    assert cal.name == wp.CameraName.FRONT and (cal.width, cal.height) == (1920, 1280)
    assert len(cal.intrinsic) == 9 and len(cal.extrinsic.transform) == 16
    img = cv2.imdecode(np.frombuffer(f0.images[0].image, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (1280, 1920, 3) and len(np.unique(img.reshape(-1, 3) // 16, axis=0)) > 8
    pose = np.array(f0.pose.transform).reshape(4, 4)
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9) and pose[3, 3] == 1.0
    n_lab = [len(f.laser_labels) for f in frames]
    assert min(n_lab) > 0
    lab = f0.laser_labels[0]
    assert lab.type in (1, 2, 4) and lab.box.length > 0 and np.hypot(lab.box.center_x, lab.box.center_y) < 75
    # labels are in the vehicle frame: same object, world position stable under the pose
    ids = {l.id: l for l in frames[1].laser_labels}
    common = [l for l in f0.laser_labels if l.id in ids]
    assert common
    p1 = np.array(frames[1].pose.transform).reshape(4, 4)
    for l in common[:5]:
        a = pose @ [l.box.center_x, l.box.center_y, 0, 1]
        b = p1 @ [ids[l.id].box.center_x, ids[l.id].box.center_y, 0, 1]
        assert np.hypot(*(a - b)[:2]) < 2.5


def test_waymo_explanations(root):
    recs = [json.loads(x) for x in (root / "explanations.jsonl").read_text().splitlines()]
    sc = _scenarios(root)[0]
    seg = sorted((root / "perception").iterdir())[0].name[len("segment-"):-len("_with_camera_labels.tfrecord")]
    assert {r["source_id"] for r in recs} == {sc.scenario_id, seg}
    for sid in (sc.scenario_id, seg):
        mine = sorted((r for r in recs if r["source_id"] == sid), key=lambda r: r["start_us"])
        for a, b in zip(mine[:-1], mine[1:]):
            assert a["end_us"] == b["start_us"]


def test_map_features_of_a_whole_town():
    from mdnex.synth.waymo_map import LANE_ID0, map_features, signal_lanes
    from mdnex.synth.world import build_town

    town = build_town("boston-seaport", 0)
    feats = map_features(town, np.zeros(2))
    by_kind: dict = {}
    for f in feats:
        by_kind.setdefault(f.WhichOneof("feature_data"), []).append(f)
    assert len(by_kind["lane"]) == len(town.lanes)
    lane_ids = {f.id for f in by_kind["lane"]}
    stops = by_kind.get("stop_sign", [])
    n_stop_arms = sum(len(j.approaches) for j in town.junctions if j.control == "stop")
    assert len(stops) == n_stop_arms > 0
    assert all(set(f.stop_sign.lane) <= lane_ids and f.stop_sign.lane for f in stops)
    controlled = {fid for fid, *_ in signal_lanes(town)}
    assert controlled <= lane_ids
    stop_lanes = {LANE_ID0 + l.id for l in town.lanes
                  if l.junction >= 0 and town.junctions[l.junction].control == "stop"}
    assert stop_lanes and not (stop_lanes & controlled), "stop-sign junction lanes must not carry signal states"
    assert len(by_kind["crosswalk"]) == len(town.crosswalks)


def test_converted_fingerprint_does_not_depend_on_where_the_raw_files_sit(root, tmp_path):
    import shutil

    import mdnex
    from mdnex.converters.waymo.convert import convert_waymo

    seg = next((root / "perception").iterdir())
    fps = []
    for k in (0, 1):
        raw = tmp_path / f"elsewhere-{k}" / ("deeper/" * k) / "perception"
        raw.mkdir(parents=True)
        shutil.copy(seg, raw / seg.name)
        convert_waymo([str(raw)], tmp_path / f"ds{k}", window_s=4.0, stride_s=4.0)
        ds = mdnex.open_dataset(tmp_path / f"ds{k}")
        cam = ds.episode(ds.episodes["episode_id"].iloc[0]).table("camera")
        assert all(not str(f).startswith("/") for f in cam["source_file"].to_pylist())
        fps.append(ds.fingerprint)
    assert fps[0] == fps[1]
