"""nuScenes readers on real files: scene-0061 CAN bus, the real CAM_FRONT frame, the mini scene table."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import oracle_missing

from mdnex.converters.nuscenes import can as canbus
from mdnex.converters.nuscenes.jsonstream import iter_records
from mdnex.converters.nuscenes.tables import blob_timestamp_us

CAM = "samples/CAM_FRONT/n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"


@pytest.fixture(scope="module")
def nus(realdata):
    d = realdata / "nuscenes"
    if not (d / "can_bus" / "scene-0061_vehicle_monitor.json").exists():
        oracle_missing("nuScenes real files not present")
    return d


def test_can_files_parse_with_counts_and_rates_of_meta(nus):
    can = canbus.read_can(nus, "scene-0061")
    assert can.pose is None  # not part of the real-data folder
    vm, sf = can.vehicle_monitor, can.steer_feedback
    meta = json.loads((nus / "can_bus" / "scene-0061_meta.json").read_text())
    assert len(vm["utime"]) == meta["VEHICLE_MONITOR"]["message_count"] == 38
    assert len(sf["utime"]) == meta["SteerAngleFeedback"]["message_count"] == 1797
    for key, d in (("VEHICLE_MONITOR", vm), ("SteerAngleFeedback", sf)):
        span_s = (d["utime"][-1] - d["utime"][0]) * 1e-6
        assert span_s == pytest.approx(meta[key]["timespan"], abs=0.02)
        assert len(d["utime"]) / span_s == pytest.approx(meta[key]["message_freq"], rel=0.01)
    assert vm["utime"][0] == 1532402928127800 and vm["utime"][-1] == 1532402947127060
    assert meta["VEHICLE_MONITOR"]["var_stats"]["vehicle_speed"]["max"] == pytest.approx(vm["vehicle_speed"].max())


def test_can_units_sign_and_wheel_angle_agreement(nus):
    can = canbus.read_can(nus, "scene-0061")
    vm, sf = can.vehicle_monitor, can.steer_feedback
    cols = canbus.can_columns(can, vm["utime"])
    speed = cols["can_speed_mps"]
    assert speed[0] == pytest.approx(31.44 / 3.6) and speed[0] == pytest.approx(8.73, abs=0.01)
    assert speed[-1] == pytest.approx(1.70, abs=0.01)
    inside = (vm["utime"] >= sf["utime"][0]) & (vm["utime"] <= sf["utime"][-1])
    assert inside.sum() == 37
    # the wheel angle comes from steeranglefeedback [rad]; vehicle_monitor.steering is degrees
    wheel = cols["can_steering_wheel_rad"][inside]
    assert np.abs(np.degrees(wheel) - vm["steering"][inside]).max() <= 1.0
    assert np.nanmean(wheel) > 0  # scene-0061 turns left: positive (left) wheel angle
    assert sf["value"].min() == pytest.approx(0.0297, abs=1e-4) and sf["value"].max() == pytest.approx(3.0648, abs=1e-4)
    assert int(np.nansum(cols["can_left_signal"][inside].astype(float))) > 0
    # at message times the values are the messages' own: throttle {0, 48, 79} of 1000
    assert set(np.round(cols["can_throttle"], 6).tolist()) == {0.0, 0.048, 0.079}
    assert cols["can_brake"].max() == pytest.approx(6.0)
    # without steeranglefeedback the wheel angle falls back to vehicle_monitor degrees -> rad
    vm_only = canbus.can_columns(canbus.CanBus(pose=None, vehicle_monitor=vm, steer_feedback=None), vm["utime"])
    assert np.allclose(vm_only["can_steering_wheel_rad"], np.radians(vm["steering"]))
    assert not vm_only["can_interpolated"].any()


def test_real_cam_front_frame(nus):
    p = nus / CAM
    data = p.read_bytes()
    assert data[:2] == b"\xff\xd8" and len(data) == 131_197
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (900, 1600, 3)
    assert blob_timestamp_us(CAM) == 1532402927612460
    assert blob_timestamp_us("samples/LIDAR_TOP/x__LIDAR_TOP__1532402927647951.pcd.bin") == 1532402927647951
    assert blob_timestamp_us("maps/53992ee3023e5494b90c316c183be829.png") is None


def test_real_scene_table(nus):
    rows = list(iter_records(nus / "v1.0-mini_subset" / "scene.json"))
    assert [r["name"] for r in rows] == ["scene-0061", "scene-0553", "scene-0796"]
    s61 = rows[0]
    assert s61["token"] == "cc8c0bf57f984915a77078b10eb33198" and s61["nbr_samples"] == 39
    assert s61["first_sample_token"] == "ca9a282c9e77460f8360f564131a8af5"
    assert [canbus.scene_number(r["name"]) for r in rows] == [61, 553, 796]
    # none of these is on the devkit's no-CAN or route-misaligned lists
    assert not any(canbus.scene_number(r["name"]) in canbus.NO_CAN_SCENES for r in rows)
    assert [canbus.scene_number(r["name"]) in canbus.ROUTE_MISALIGNED_SCENES for r in rows] == [False, False, False]
    assert len(canbus.ROUTE_MISALIGNED_SCENES) == 87 and len(canbus.NO_CAN_SCENES) == 21


def test_real_can_and_image_through_the_converter(nus, tmp_path):
    """The real scene-0061 CAN files and CAM_FRONT frame inside a minimal dataroot on their clock."""
    import shutil

    import mdnex
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.converters.nuscenes.minimal import write_dataroot

    root = write_dataroot(tmp_path / "nus", n_scenes=1, duration_s=19.0, names=["scene-0061"],
                          start_us=1532402927647951 - 2_000)
    for msg in ("vehicle_monitor", "steeranglefeedback"):
        shutil.copy(nus / "can_bus" / f"scene-0061_{msg}.json", root / "can_bus" / f"scene-0061_{msg}.json")
    sd = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    first_cam = next(r for r in sd if "CAM_FRONT" in r["filename"] and r["is_key_frame"])
    (root / first_cam["filename"]).write_bytes((nus / CAM).read_bytes())
    s = convert_nuscenes(root, "v1.0-mini", tmp_path / "ds")
    assert s.converted == 1, s.failed
    e = mdnex.open_dataset(tmp_path / "ds").episode("scene-0061")
    f = e.frames()
    t = f["timestamp_us"].to_numpy()
    vm = json.loads((nus / "can_bus" / "scene-0061_vehicle_monitor.json").read_text())
    inside = (t >= vm[0]["utime"]) & (t <= vm[-1]["utime"])
    speed = f["can_speed_mps"].to_numpy()
    assert np.isnan(speed[~inside]).all() and not np.isnan(speed[inside]).any()
    assert 1.69 <= np.nanmin(speed) and np.nanmax(speed) <= 8.74
    assert np.nanmean(f["can_steering_wheel_rad"]) > 0
    cam = e.table("camera").to_pandas()
    assert cam["jpeg"].iloc[0] == (nus / CAM).read_bytes()
