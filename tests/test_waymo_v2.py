"""Waymo perception v2 Parquet folders: real components, optional parts missing or broken."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

SEG = "10023947602400723454_1120_000_1140_000"


def test_real_components_shape(realdata):
    pose = pq.read_table(realdata / "waymo/v2/vehicle_pose" / f"{SEG}.parquet")
    assert pose.num_rows == 199 and pose.num_columns == 3
    t = pose.schema.field("[VehiclePoseComponent].world_from_vehicle.transform").type
    assert t.list_size == 16 and str(t.value_type) == "float"
    hkp = pq.read_table(realdata / "waymo/v2/camera_hkp" / f"{SEG}.parquet")
    assert hkp.num_rows == 15_844 and hkp.num_columns == 12
    assert str(hkp.schema.field("key.camera_name").type) == "string"


def test_v2_segment_log(realdata):
    from mdnex.converters.waymo.v2 import v2_segment_to_log

    log = v2_segment_to_log(realdata / "waymo/v2", SEG)
    assert log.n_frames == 199 and np.all(np.diff(log.timestamps_us) == 100_000)
    assert np.hypot(np.diff(log.ego_x_m), np.diff(log.ego_y_m)).sum() == pytest.approx(7.54, abs=0.05)
    assert log.ego_x_m[0] == pytest.approx(860.59, abs=0.01) and log.ego_y_m[0] == pytest.approx(15568.67, abs=0.01)
    assert log.lineage["components_used"] == ["vehicle_pose"]
    assert set(log.lineage["components_missing"]) == {"camera_image", "lidar_box", "stats"}
    assert log.lineage["components_present"] == ["camera_hkp", "vehicle_pose"]
    assert log.cameras == [] and len(log.agents) == 0


def test_v2_convert_and_broken_optional_component(realdata, tmp_path):
    import mdnex
    from mdnex.converters.waymo.convert import convert_waymo
    from mdnex.io.validate import validate_dataset

    root = tmp_path / "v2"
    shutil.copytree(realdata / "waymo/v2", root)
    (root / "lidar_box").mkdir()
    (root / "lidar_box" / f"{SEG}.parquet").write_bytes(b"PAR1 not really parquet")
    s = convert_waymo([str(root)], tmp_path / "ds")
    assert s.failed == {} and s.episodes_written == 1
    assert validate_dataset(tmp_path / "ds") == []
    ds = mdnex.open_dataset(tmp_path / "ds")
    row = ds.episodes.iloc[0]
    assert row["n_frames"] == 199 and row["source_dataset"] == "waymo-perception-v2" and not row["has_camera"]
    lin = ds.episode(row["episode_id"]).lineage
    assert "lidar_box" in lin["components_failed"] and "unreadable Parquet" in lin["components_failed"]["lidar_box"]


def test_v2_missing_vehicle_pose_is_not_a_segment(realdata, tmp_path):
    from mdnex.converters.waymo.v2 import is_v2_root

    shutil.copytree(realdata / "waymo/v2/camera_hkp", tmp_path / "camera_hkp")
    assert not is_v2_root(tmp_path) and is_v2_root(realdata / "waymo/v2")


def _write_components(realdata, root):
    """camera_image, camera_calibration, lidar_box and stats components from the real Frame,
    placed on the real vehicle_pose timestamps (v2 column naming, int8 camera keys)."""
    import pyarrow as pa

    from mdnex.converters.waymo.perception import frame_contents
    from mdnex.io import tfrecord
    from mdnex.io import waymo_protos as wp

    frame = wp.Frame.FromString(tfrecord.read_records(realdata / "waymo/pvps_data_one_frame.tfrecord")[0])
    fc = frame_contents(frame, "t")
    t = pq.read_table(root / "vehicle_pose" / f"{SEG}.parquet").column("key.frame_timestamp_micros").to_numpy()
    img_t = t[[0, 100, 198]]
    front = fc.images["FRONT"][1]
    left = fc.images["FRONT_LEFT"][1]
    n = len(img_t)
    C = "[CameraImageComponent]."
    cam = pa.table({"key.segment_context_name": [SEG] * 2 * n,
                    "key.frame_timestamp_micros": np.repeat(img_t, 2),
                    "key.camera_name": pa.array([1, 2] * n, pa.int8()),
                    C + "image": pa.array([front, left] * n, pa.binary()),
                    C + "pose_timestamp": np.repeat(img_t / 1e6 + 0.052, 2)})
    for d in ("camera_image", "camera_calibration", "lidar_box", "stats"):
        (root / d).mkdir()
    pq.write_table(cam, root / "camera_image" / f"{SEG}.parquet")
    cal = fc.calibrations["FRONT"]
    K = "[CameraCalibrationComponent]."
    intr = dict(zip(["f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3"], cal.intrinsic))
    pq.write_table(pa.table({"key.segment_context_name": [SEG], "key.camera_name": pa.array([1], pa.int8()),
                             **{K + f"intrinsic.{k}": [v] for k, v in intr.items()},
                             K + "extrinsic.transform": pa.array([list(cal.extrinsic.transform)],
                                                                 pa.list_(pa.float64(), 16)),
                             K + "width": pa.array([cal.width], pa.int32()),
                             K + "height": pa.array([cal.height], pa.int32())}),
                   root / "camera_calibration" / f"{SEG}.parquet")
    lab = fc.labels
    L = "[LiDARBoxComponent]."
    box_t = t[:10]
    rep = lambda v: np.tile(np.asarray(v), len(box_t))  # noqa: E731
    type_ids = {"TYPE_VEHICLE": 1, "TYPE_PEDESTRIAN": 2, "TYPE_SIGN": 3, "TYPE_CYCLIST": 4}
    pq.write_table(pa.table({
        "key.segment_context_name": [SEG] * len(lab) * len(box_t),
        "key.frame_timestamp_micros": np.repeat(box_t, len(lab)), "key.laser_object_id": rep(lab["track_id"]),
        L + "box.center.x": rep(lab["x_m"]), L + "box.center.y": rep(lab["y_m"]), L + "box.center.z": rep(lab["z_m"]),
        L + "box.size.x": rep(lab["length_m"]), L + "box.size.y": rep(lab["width_m"]),
        L + "box.size.z": rep(lab["height_m"]), L + "box.heading": rep(lab["yaw_rad"]),
        L + "type": pa.array(rep(lab["source_class"].map(type_ids)), pa.int8())}),
        root / "lidar_box" / f"{SEG}.parquet")
    S = "[StatsComponent]."
    pq.write_table(pa.table({"key.segment_context_name": [SEG], "key.frame_timestamp_micros": t[:1],
                             S + "time_of_day": ["Day"], S + "location": ["location_phx"], S + "weather": ["sunny"]}),
                   root / "stats" / f"{SEG}.parquet")
    return front


def test_v2_all_components(realdata, tmp_path):
    from mdnex.converters.waymo.v2 import v2_segment_to_log

    root = tmp_path / "v2"
    shutil.copytree(realdata / "waymo/v2", root)
    front = _write_components(realdata, root)
    log = v2_segment_to_log(root, SEG)
    assert sorted(log.lineage["components_used"]) == ["camera_calibration", "camera_image", "lidar_box", "stats",
                                                      "vehicle_pose"]
    assert len(log.cameras) == 3 and all(c.jpeg == front for c in log.cameras)
    assert log.camera_calibration.fx == pytest.approx(2044.51, abs=0.01)
    assert log.location == "location_phx" and "time_of_day:day" in log.tags
    assert log.agents["frame_index"].max() == 9 and log.agents.groupby("frame_index").size().tolist() == [75] * 10
    assert set(log.agents["agent_class"]) == {"vehicle", "pedestrian", "other", "cyclist"}
