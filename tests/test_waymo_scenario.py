"""WOMD Scenario: the project's protos on the real file, decoding, conversion, validation."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
import shapely

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.io import tfrecord
from mdnex.io import waymo_protos as wp

SCENARIO = "waymo/womd_scenario_input.tfrecord"


@pytest.fixture(scope="module")
def payload(realdata):
    return tfrecord.read_records(realdata / SCENARIO)[0]


@pytest.fixture(scope="module")
def scenario(payload):
    return wp.Scenario.FromString(payload)


@pytest.fixture(scope="module")
def converted(realdata, tmp_path_factory):
    from mdnex.converters.waymo.convert import convert_waymo

    out = tmp_path_factory.mktemp("womd") / "ds"
    summary = convert_waymo([str(realdata / SCENARIO)], out)
    return out, summary


def test_proto_counts_on_real_scenario(scenario):
    assert scenario.scenario_id == "ee519cf571686d19"
    assert len(scenario.timestamps_seconds) == 91 and scenario.current_time_index == 10
    assert len(scenario.tracks) == 257 and scenario.sdc_track_index == 256
    sdc = scenario.tracks[256]
    assert sdc.id == 2893 and sdc.object_type == wp.enum_value(wp.Track, "ObjectType", "TYPE_VEHICLE")
    assert all(len(t.states) == 91 for t in scenario.tracks)
    types = Counter(t.object_type for t in scenario.tracks)
    assert types == {1: 189, 2: 68}
    assert [r.track_index for r in scenario.tracks_to_predict] == [18, 234, 229, 26]
    assert list(scenario.objects_of_interest) == [625, 2694]
    kinds = Counter(f.WhichOneof("feature_data") for f in scenario.map_features)
    assert kinds == {"lane": 114, "road_line": 12, "road_edge": 75, "crosswalk": 4, "stop_sign": 4, "speed_bump": 6}
    assert len(scenario.dynamic_map_states) == 91
    assert all(len(d.lane_states) == 0 for d in scenario.dynamic_map_states)


def test_unknown_field_kept_and_reserialised(scenario, payload):
    again = scenario.SerializeToString()
    assert len(again) == len(payload) and sorted(again) == sorted(payload)
    assert wp.Scenario.FromString(again) == scenario


def test_record_type_detection(payload, realdata):
    from mdnex.converters.waymo.wire import detect_record_type

    assert detect_record_type(payload) == "scenario"
    assert detect_record_type(tfrecord.read_records(realdata / "waymo/pvps_data_one_frame.tfrecord")[0]) == "frame"
    assert detect_record_type(b"\xff\xff\xff") is None


def test_decoded_log(scenario):
    from mdnex.converters.waymo.scenario import scenario_to_log

    log = scenario_to_log(scenario, "test")
    assert log.n_frames == 91 and np.all(np.diff(log.timestamps_us) == 100_000)
    assert log.vehicle.length_m == pytest.approx(5.286, abs=1e-3)
    assert log.vehicle.rear_axle_to_center_m == pytest.approx(0.3 * 5.286, abs=1e-3)
    # Rear axle sits behind the box centre along the heading.
    st = scenario.tracks[256].states[0]
    assert log.ego_x_m[0] == pytest.approx(st.center_x - 0.3 * st.length * np.cos(st.heading), abs=1e-3)
    path = np.hypot(np.diff(log.ego_x_m), np.diff(log.ego_y_m)).sum()
    assert 25.0 < path < 26.5
    turn = np.unwrap(log.ego_yaw_rad)[-1] - log.ego_yaw_rad[0]
    assert turn == pytest.approx(-1.386, abs=0.02)
    assert log.agents["track_id"].nunique() <= 256 and "2893" not in set(log.agents["track_id"])
    assert set(log.agents["agent_class"]) == {"vehicle", "pedestrian"}
    assert set(log.agents["source_class"]) == {"TYPE_VEHICLE", "TYPE_PEDESTRIAN"}
    # Valid agents at the current step (55 vehicles + 29 pedestrians, minus the SDC).
    now = log.agents[log.agents.frame_index == 10]
    assert Counter(now.agent_class) == {"vehicle": 54, "pedestrian": 29}
    layers = Counter(log.map["layer"])
    assert layers == {"lane_centerline": 114, "lane_polygon": 114, "road_divider": 10, "lane_divider": 2,
                      "road_edge": 75, "crosswalk": 4, "stop_sign": 4, "speed_bump": 6}
    lanes = log.map[log.map.layer == "lane_centerline"]
    assert np.allclose(lanes["speed_limit_mps"], 15 * 0.44704)
    assert (lanes["lane_type"] == "surface_street").all()
    assert (lanes["entry_ids"].map(len) > 0).sum() == 105 and (lanes["exit_ids"].map(len) > 0).sum() == 104
    assert (lanes["left_neighbor_ids"].map(len) > 0).sum() == 41
    polys = log.map[log.map.layer == "lane_polygon"]
    assert shapely.is_valid(polys["geometry"].to_numpy()).all()
    widths = polys["attributes_json"].map(lambda a: json.loads(a)["mean_width_m"])
    assert 3.0 < widths.median() < 5.5  # boundary distances (wide SF lanes, curbs), clipped to 6 m
    # Each derived surface contains its own centreline.
    cl = lanes.set_index("element_id")["geometry"]
    inside = [shapely.intersection(cl[eid.split("#")[0]], g).length / cl[eid.split("#")[0]].length
              for eid, g in zip(polys["element_id"], polys["geometry"])]
    assert np.median(inside) > 0.99
    assert len(log.signals) == 0
    assert log.lineage["labels"] == "inverse-rollout-model"


def test_convert_validate_and_bev(converted):
    import mdnex
    from mdnex.io.validate import validate_dataset

    out, summary = converted
    assert summary.failed == {} and summary.episodes_written == 1
    assert validate_dataset(out) == []
    ds = mdnex.open_dataset(out)
    row = ds.episodes.iloc[0]
    assert row["source"] == "waymo" and row["source_dataset"] == "womd-scenario" and row["n_frames"] == 91
    assert row["heading_change_rad"] == pytest.approx(-1.386, abs=0.02)
    ep = ds.episode(row["episode_id"])
    assert json.loads(row["lineage_json"])["labels"] == "inverse-rollout-model"
    fr = ep.frames()
    assert fr["x_m"].iloc[0] == 0 and fr["y_m"].iloc[0] == 0
    assert (fr["steer_rad"].iloc[5:80] < 0).mean() > 0.8  # right turn: steering right (negative)
    bev = ep.bev([0, 45])
    assert bev.shape == (2, len(C.BEV_LAYERS), 256, 256)
    for layer in ("lane_centerline", "road_edge", "lane_surface", "drivable_area"):
        assert bev[0, C.BEV_LAYERS.index(layer)].sum() > 100, layer
    # The ego stands on a lane surface at the logged pose (crop centre pixel 127, 127).
    assert bev[:, C.BEV_LAYERS.index("drivable_area"), 120:135, 120:135].any(axis=(1, 2)).all()
    assert ep.map()["layer"].isin(C.MAP_LAYERS).all()


def test_resume_skips_done(converted, realdata):
    from mdnex.converters.waymo.convert import convert_waymo

    out, _ = converted
    again = convert_waymo([str(realdata / SCENARIO)], out)
    assert again.skipped == 1 and again.converted == 0 and again.failed == {}


def test_fast_track_path_matches_message_path(scenario, payload):
    from mdnex.converters.waymo.scenario import track_arrays, track_arrays_fast

    a, b = track_arrays(scenario), track_arrays_fast(payload, 91)
    assert b is not None
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and np.array_equal(a[3], b[3])
    for k in a[2]:
        assert np.array_equal(a[2][k], b[2][k], equal_nan=True), k


def test_fast_track_path_handles_other_layouts(scenario):
    from mdnex.converters.waymo.scenario import track_arrays, track_arrays_fast

    small = wp.Scenario()
    small.timestamps_seconds.extend([0.0, 0.1, 0.2])
    for tid in (7, -1):
        tr = small.tracks.add(id=tid, object_type=2)
        tr.states.add(center_x=1.5, valid=True)
        tr.states.add()
        tr.states.add(center_x=2.0, center_y=-3.0, heading=0.5, valid=True, velocity_x=1.0)
    got = track_arrays_fast(small.SerializeToString(), 3)
    ref = track_arrays(small)
    assert got is not None and list(got[0]) == [7, -1]
    for k in ref[2]:
        assert np.array_equal(ref[2][k], got[2][k]), k
    assert np.array_equal(ref[3], got[3])
    # A field the fast path does not know (field 12 in a state) sends it back to the message path.
    tr0 = wp.Track(id=7, object_type=2)
    body = tr0.SerializeToString()
    for k, st in enumerate(small.tracks[0].states):
        b = st.SerializeToString() + (b"\x60\x01" if k == 0 else b"")
        body += b"\x1a" + bytes([len(b)]) + b
    head = wp.Scenario(timestamps_seconds=[0.0, 0.1, 0.2]).SerializeToString()
    blob = head + b"\x12" + bytes([len(body)]) + body
    assert wp.Scenario.FromString(blob).tracks[0].states[0].center_x == 1.5
    assert track_arrays_fast(blob, 3) is None


def test_nan_states_are_missing_not_poses(scenario):
    from mdnex.converters.waymo.scenario import scenario_to_log

    bad = wp.Scenario()
    bad.CopyFrom(scenario)
    bad.tracks[256].states[40].center_x = float("nan")
    bad.tracks[0].states[5].heading = float("inf")
    log = scenario_to_log(bad, "nan-test")
    assert np.isfinite(log.ego_x_m).all() and log.ego_interpolated[40] and log.ego_interpolated.sum() == 1
    assert np.isfinite(log.agents[["x_m", "y_m", "yaw_rad"]].to_numpy()).all()
    for t in bad.tracks[256].states:
        t.valid = False
    with pytest.raises(MdnexError, match="ego track has 0 valid states"):
        scenario_to_log(bad, "nan-test")
