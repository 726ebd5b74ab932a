"""Perception Frame: real frame decoding (images, calibration, labels) and segment conversion."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from mdnex.errors import MdnexError
from mdnex.io import tfrecord
from mdnex.io import waymo_protos as wp

FRAME = "waymo/pvps_data_one_frame.tfrecord"


@pytest.fixture(scope="module")
def raw(realdata):
    return tfrecord.read_records(realdata / FRAME)[0]


@pytest.fixture(scope="module")
def frame(raw):
    return wp.Frame.FromString(raw)


def test_frame_round_trips_byte_exact(frame, raw):
    assert frame.SerializeToString() == raw


def test_images_calibration_labels(frame, realdata):
    from mdnex.converters.waymo.perception import camera_calibration, frame_contents

    fc = frame_contents(frame, "test")
    assert fc.context_name == "1024360143612057520_3580_000_3600_000"
    assert fc.timestamp_us == 1553735853462203
    assert np.allclose(fc.world_from_vehicle[:3, 3], (-25211.26, 42391.08, -160.62), atol=0.01)
    sizes = {k: len(v[1]) for k, v in fc.images.items()}
    assert sizes == {"FRONT": 446_413, "FRONT_LEFT": 545_376, "FRONT_RIGHT": 460_925, "SIDE_LEFT": 248_605,
                     "SIDE_RIGHT": 275_682}
    assert fc.images["FRONT"][1] == (realdata / "waymo" / "front.jpg").read_bytes()
    assert len(fc.labels) == 75
    assert Counter(fc.labels["source_class"]) == {"TYPE_VEHICLE": 37, "TYPE_PEDESTRIAN": 12, "TYPE_SIGN": 25,
                                                  "TYPE_CYCLIST": 1}
    assert Counter(fc.labels["agent_class"]) == {"vehicle": 37, "pedestrian": 12, "other": 25, "cyclist": 1}
    assert fc.map_features == [] and fc.map_pose_offset is None
    assert fc.stats["location"] == "location_sf" and fc.stats["laser_object_counts"]["TYPE_VEHICLE"] == 37
    cal = camera_calibration(fc.calibrations["FRONT"], "test")
    assert (cal.fx, cal.cx, cal.cy) == pytest.approx((2044.51, 949.57, 633.24), abs=0.01)
    assert (cal.width_px, cal.height_px) == (1920, 1280)
    assert cal.distortion[:2] == pytest.approx((0.0404, -0.33), abs=1e-3)
    m = np.array(cal.ego_from_camera).reshape(4, 4)
    assert m[:3, 3] == pytest.approx((1.539, -0.024, 2.115), abs=1e-3)
    # mdnex optical axes: camera z (forward) ~ vehicle +x, camera x (right) ~ vehicle -y.
    assert m[:3, 2] == pytest.approx((1, 0, 0), abs=0.01) and m[:3, 0] == pytest.approx((0, -1, 0), abs=0.01)


def _segment(raw: bytes, path, n: int = 12, speed_mps: float = 5.0) -> None:
    """A moving multi-frame segment made from the real frame (images and labels kept)."""
    frames = []
    for k in range(n):
        f = wp.Frame.FromString(raw)
        f.timestamp_micros += k * 100_000
        m = np.array(f.pose.transform).reshape(4, 4)
        m[:3, 3] += m[:3, 0] * speed_mps * 0.1 * k
        f.pose.transform[:] = m.ravel().tolist()
        for img in f.images:
            img.pose_timestamp += k * 0.1
        frames.append(f.SerializeToString())
    tfrecord.write_records(path, frames)


def test_single_frame_file_is_one_line_failure(realdata, tmp_path):
    from mdnex.converters.waymo.convert import convert_waymo

    s = convert_waymo([str(realdata / FRAME)], tmp_path / "ds")
    (item, msg), = s.failed.items()
    assert "ego track has 1 valid states" in msg and "\n" not in msg and FRAME.split("/")[-1] in msg


def test_segment_conversion_with_camera(raw, realdata, tmp_path):
    import mdnex
    from mdnex.converters.waymo.convert import convert_waymo
    from mdnex.io.validate import validate_dataset

    seg = tmp_path / "segment.tfrecord"
    _segment(raw, seg)
    s = convert_waymo([str(seg)], tmp_path / "ds")
    assert s.failed == {} and s.episodes_written == 1
    assert validate_dataset(tmp_path / "ds") == []
    ds = mdnex.open_dataset(tmp_path / "ds")
    row = ds.episodes.iloc[0]
    assert row["source_dataset"] == "waymo-perception" and row["location"] == "location_sf"
    assert row["n_frames"] == 12 and row["has_camera"]
    assert row["route_length_m"] == pytest.approx(5.5, abs=0.05)
    ep = ds.episode(row["episode_id"])
    jpegs = ep.camera_jpeg()
    assert sorted(jpegs) == list(range(12))
    assert jpegs[0] == (realdata / "waymo" / "front.jpg").read_bytes()
    assert ep.camera_image(3).shape == (1280, 1920, 3)
    assert abs(ep.frames()["image_offset_us"].iloc[0]) < 50_000
    assert ep.camera_calibration.fx == pytest.approx(2044.51, abs=0.01)
    agents = ep.agents()
    assert agents.groupby("frame_index").size().tolist() == [75] * 12
    # The labels are copied in the vehicle frame, so in the world they move exactly with the ego.
    fr = ep.frames()
    first = agents[agents.frame_index == 0].set_index("track_id")
    last = agents[agents.frame_index == 11].set_index("track_id").loc[first.index]
    for c in ("x_m", "y_m"):
        assert np.allclose(last[c] - first[c], fr[c].iloc[11] - fr[c].iloc[0], atol=1e-6)


def test_corrupt_frame_proto_is_reported(tmp_path):
    from mdnex.converters.waymo.perception import read_segment

    p = tmp_path / "bad.tfrecord"
    tfrecord.write_records(p, [b"\x0a\xff\xff\xff\x0f"])
    with pytest.raises(MdnexError, match="not a valid Frame proto"):
        read_segment(p)


def test_segment_map_features_and_pose_offset(raw, realdata, tmp_path):
    from mdnex.converters.waymo.perception import segment_to_log

    scenario = wp.Scenario.FromString(tfrecord.read_records(realdata / "waymo/womd_scenario_input.tfrecord")[0])
    frames = []
    for k in range(3):
        f = wp.Frame.FromString(raw)
        del f.images[1:]
        f.timestamp_micros += k * 100_000
        if k == 0:
            f.map_features.extend(scenario.map_features)
        f.map_pose_offset.x, f.map_pose_offset.y, f.map_pose_offset.z = 1.5, -2.0, 0.25
        frames.append(f.SerializeToString())
    p = tmp_path / "seg_map.tfrecord"
    tfrecord.write_records(p, frames)
    log = segment_to_log(p)
    layers = Counter(log.map["layer"])
    assert len(log.map) == 215 + 114 and layers["lane_centerline"] == 114 and layers["lane_polygon"] == 114
    pose = np.array(wp.Frame.FromString(raw).pose.transform).reshape(4, 4)
    assert log.ego_x_m[0] == pytest.approx(pose[0, 3] + 1.5) and log.ego_y_m[0] == pytest.approx(pose[1, 3] - 2.0)
    assert log.lineage["map_pose_offset_applied"] == [1.5, -2.0, 0.25]
