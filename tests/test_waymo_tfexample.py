"""WOMD tf.Example: built from the real Scenario, decoded back, and agreeing with the Scenario path."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from mdnex.errors import MdnexError
from mdnex.io import tfrecord
from mdnex.io import waymo_protos as wp


@pytest.fixture(scope="module")
def scenario(realdata):
    return wp.Scenario.FromString(tfrecord.read_records(realdata / "waymo/womd_scenario_input.tfrecord")[0])


@pytest.fixture(scope="module")
def example(scenario):
    from mdnex.converters.waymo.tfexample import scenario_to_example

    return wp.Example.FromString(scenario_to_example(scenario).SerializeToString())


def _n(ex, key):
    f = ex.features.feature[key]
    return len(getattr(f, f.WhichOneof("kind")).value)


def test_fixed_sizes(example):
    from mdnex.converters.waymo.wire import detect_record_type

    assert detect_record_type(example.SerializeToString()) == "tf_example"
    assert _n(example, "state/id") == 128 and _n(example, "state/past/x") == 1280
    assert _n(example, "state/current/x") == 128 and _n(example, "state/future/x") == 10_240
    assert _n(example, "roadgraph_samples/xyz") == 60_000 and _n(example, "roadgraph_samples/type") == 20_000
    assert _n(example, "traffic_light_state/past/state") == 160 and _n(example, "traffic_light_state/future/id") == 1280
    assert len(example.features.feature) == 72
    is_sdc = np.array(example.features.feature["state/is_sdc"].int64_list.value)
    assert is_sdc.sum() == 1 and is_sdc[0] == 1


def test_example_agrees_with_scenario(example, scenario):
    from mdnex.converters.waymo.scenario import scenario_to_log
    from mdnex.converters.waymo.tfexample import example_to_log

    a, b = scenario_to_log(scenario, "s"), example_to_log(example, "e")
    assert b.n_frames == a.n_frames == 91 and b.source_id == "ee519cf571686d19"
    # float32 storage in tf.Example: sub-millimetre agreement.
    assert np.abs(a.ego_x_m - b.ego_x_m).max() < 1e-3 and np.abs(a.ego_y_m - b.ego_y_m).max() < 1e-3
    assert b.vehicle.length_m == pytest.approx(a.vehicle.length_m, abs=1e-4)
    assert Counter(b.map["layer"]) == Counter(a.map["layer"])
    # 128 slots keep the SDC and 127 of the other 256 tracks.
    assert b.agents["track_id"].nunique() <= 127
    common = a.agents.merge(b.agents, on=["frame_index", "track_id"], suffixes=("_s", "_e"))
    assert len(common) == len(b.agents)
    assert np.abs(common["x_m_s"] - common["x_m_e"]).max() < 1e-3
    assert b.lineage["map_gaps"].startswith("no lane topology")


def test_roadgraph_padding_and_types():
    from mdnex.converters.waymo.tfexample import roadgraph_table

    xyz = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 5, 0], [0, 0, 0], [9, 9, 9]], float)
    types = np.array([2, 2, 2, 17, 7, -1])
    ids = np.array([10, 10, 10, 11, 12, -1])
    valid = np.array([1, 1, 1, 1, 1, 0])
    df, rep = roadgraph_table(xyz, types, ids, valid)
    assert list(df["layer"]) == ["lane_centerline", "stop_sign"] and rep["skipped_degenerate"] == 1
    assert df.iloc[0]["lane_type"] == "surface_street" and df.iloc[0]["geometry"].length == pytest.approx(2.0)


def test_missing_feature_is_one_line_error(example):
    from mdnex.converters.waymo.tfexample import example_to_log

    broken = wp.Example()
    broken.CopyFrom(example)
    del broken.features.feature["state/is_sdc"]
    with pytest.raises(MdnexError, match="lacks the feature 'state/is_sdc'"):
        example_to_log(broken, "file.tfrecord@0")


def test_tfexample_file_converts(example, tmp_path):
    from mdnex.converters.waymo.convert import convert_waymo, plan_items
    from mdnex.io.validate import validate_dataset

    p = tmp_path / "training_tfexample.tfrecord-00000-of-00001"
    tfrecord.write_records(p, [example.SerializeToString(), example.SerializeToString()])
    items = plan_items([str(p)])
    assert [i.kind for i in items] == ["tf_example", "tf_example"] and items[1].offset > 0
    s = convert_waymo([str(p)], tmp_path / "ds")
    assert s.failed == {} and s.converted == 2
    assert validate_dataset(tmp_path / "ds") == []


def _synthetic_scenario(span_s: float, n_tracks: int = 4):
    """A 91-step Scenario spanning ``span_s`` [s]: SDC + straight-driving tracks, one lane, one signal."""
    sc = wp.Scenario(scenario_id="synthetic-span", current_time_index=10, sdc_track_index=0)
    t_s = np.linspace(0.0, span_s, 91)
    sc.timestamps_seconds.extend(t_s.tolist())
    for k in range(n_tracks):
        tr = sc.tracks.add(id=100 + k, object_type=1)
        for t in t_s:
            tr.states.add(center_x=5.0 * t, center_y=4.0 * k, center_z=0.0, heading=0.0, length=4.5,
                          width=2.0, height=1.6, velocity_x=5.0, velocity_y=0.0, valid=True)
    lane = sc.map_features.add(id=7)
    lane.lane.type = 2
    for x in range(0, 60, 5):
        lane.lane.polyline.add(x=float(x), y=0.0, z=0.0)
    for _ in t_s:
        ls = sc.dynamic_map_states.add().lane_states.add(lane=7, state=6)
        ls.stop_point.x, ls.stop_point.y, ls.stop_point.z = 50.0, 0.0, 0.0
    return sc


@pytest.mark.parametrize("span_s", [8.9705, 8.972, 8.9749, 8.975, 9.0])
def test_last_frame_has_agents_ego_and_signals_alike(span_s):
    """Spans in [8.970, 8.975) s: the grid must not end more than the snap tolerance past the last step."""
    from mdnex.converters.waymo.log import SNAP_US
    from mdnex.converters.waymo.tfexample import example_to_log, scenario_to_example

    ex = wp.Example.FromString(scenario_to_example(_synthetic_scenario(span_s)).SerializeToString())
    log = example_to_log(ex, "synthetic")
    last = log.n_frames - 1
    assert log.n_frames == (90 if span_s < 8.975 else 91)
    assert log.timestamps_us[-1] <= round(span_s * 1e6) + SNAP_US
    per_frame = log.agents.groupby("frame_index").size()
    # Every frame, the last included, has all 3 non-SDC tracks, a measured ego pose and the signal.
    assert list(per_frame.index) == list(range(log.n_frames)) and (per_frame == 3).all()
    assert not log.ego_interpolated.any()
    assert sorted(log.signals["frame_index"]) == list(range(log.n_frames))
    row = log.agents[(log.agents.frame_index == last) & (log.agents.track_id == "101")].iloc[0]
    assert row.x_m == pytest.approx(5.0 * log.timestamps_us[-1] * 1e-6, abs=1e-3)
    assert log.ego_x_m[-1] == pytest.approx(5.0 * log.timestamps_us[-1] * 1e-6 - 0.3 * 4.5, abs=1e-3)
