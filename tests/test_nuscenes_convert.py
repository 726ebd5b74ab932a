"""nuScenes converter on a minimal raw dataroot: ego, agents, camera, CAN, map, explanations, ledger."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
from click.testing import CliRunner

import mdnex
from mdnex import constants as C
from mdnex.cli import main
from mdnex.converters.nuscenes import convert_nuscenes
from mdnex.converters.nuscenes.jsonstream import iter_records
from mdnex.converters.nuscenes.maps import discretize_arcline
from mdnex.converters.nuscenes.minimal import write_dataroot
from mdnex.converters.nuscenes.scene import agent_class
from mdnex.errors import MdnexError

L = {name: k for k, name in enumerate(C.BEV_LAYERS)}


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("nus")
    data = write_dataroot(root / "nuscenes")
    summary = convert_nuscenes(data, "v1.0-mini", root / "ds")
    return data, root / "ds", summary


def test_scenes_convert_with_tags_and_flags(converted):
    data, out, summary = converted
    assert summary.converted == 2 and not summary.failed
    ds = mdnex.open_dataset(out)
    eps = ds.episodes.set_index("episode_id")
    assert list(eps.index) == ["scene-0001", "scene-0002"]
    a, b = eps.loc["scene-0001"], eps.loc["scene-0002"]
    assert a["has_can"] and not b["has_can"] and a["has_camera"] and a["has_explanations"]
    assert "no_can" in b["tags"] and "missing_images" in b["tags"] and "no_can" not in a["tags"]
    assert a["n_frames"] == 121 and b["n_frames"] == 81  # 12 s and 8 s at 10 Hz
    assert a["heading_change_rad"] == pytest.approx(np.pi / 2, abs=1e-3)
    assert a["vehicle_length_m"] == pytest.approx(C.DEFAULT_VEHICLE_LENGTH_M)
    assert json.loads(a["lineage_json"])["ego_source"] == "can_pose"
    assert json.loads(b["lineage_json"])["ego_source"] == "ego_pose"


def test_ego_track_can_columns_and_fallback(converted):
    _, out, _ = converted
    e = mdnex.open_dataset(out).episode("scene-0001")
    f = e.frames()
    dt = np.diff(f["timestamp_us"].to_numpy())
    assert (dt == 100_000).all()
    assert np.allclose(f["speed_mps"].iloc[2:-2], 6.0, atol=0.05)
    assert f["x_m"].iloc[0] == 0 and f["yaw_rad"].iloc[-1] == pytest.approx(np.pi / 2, abs=1e-6)
    # the CAN pose stream starts 15 ms after the first keyframe (frame 0 extrapolated) and ends
    # 0.3 s before the last one (those frames come from ego_pose); all of them are flagged
    assert f["pose_interpolated"].iloc[-3:].all() and f["pose_interpolated"].iloc[0]
    assert not f["pose_interpolated"].iloc[1:-4].any()
    assert np.allclose(f["speed_mps"], 6.0, atol=0.05)
    assert f["can_speed_mps"].dropna().between(5.99, 6.01).all()
    wheel = f["can_steering_wheel_rad"].to_numpy()
    turning = (f["steer_rad"].abs() > 0.3).to_numpy()
    assert np.nanmin(wheel[turning]) > 0.3 * 15  # left turn: positive steering wheel angle
    assert f["can_left_signal"].astype("boolean").sum() > 0
    assert f["can_throttle"].dropna().eq(0.048).all()


def test_agents_are_interpolated_mapped_and_sized(converted):
    _, out, _ = converted
    e = mdnex.open_dataset(out).episode("scene-0001")
    ag = e.agents()
    by = ag.groupby("agent_class")
    assert set(by.groups) == {"vehicle", "pedestrian", "traffic_cone"}
    car = ag[ag["agent_class"] == "vehicle"]
    assert car["length_m"].iloc[0] == pytest.approx(4.6) and car["width_m"].iloc[0] == pytest.approx(1.9)
    assert len(car) == 121 and 0.7 < car["interpolated"].mean() < 0.85
    fr = e.frames().set_index("frame_index")
    ahead = car.set_index("frame_index")
    # the lead car stays 15 m (path) + 1.35 m (box centre) ahead on the straight
    assert np.allclose(ahead["x_m"].loc[0:40] - fr["x_m"].loc[0:40], 16.35, atol=0.05)
    assert np.allclose(ahead["vx_mps"].loc[5:40], 6.0, atol=0.05)
    ped = ag[ag["agent_class"] == "pedestrian"]
    assert ped["frame_index"].min() > 10 and ped["frame_index"].max() < 70


def test_camera_bytes_are_copied_and_calibrated(converted):
    data, out, _ = converted
    e = mdnex.open_dataset(out).episode("scene-0001")
    cam = e.table("camera").to_pandas()
    assert len(cam) == 121
    for _, r in cam.iloc[::20].iterrows():
        assert r["jpeg"] == (data / r["source_file"]).read_bytes()
        assert str(r["timestamp_us"]) in r["source_file"]
    f = e.frames()
    assert f["image_offset_us"].abs().max() <= C.CAMERA_MATCH_TOLERANCE_US
    cal = e.camera_calibration
    assert cal.fx == pytest.approx(126.64) and (cal.width_px, cal.height_px) == (160, 90)
    T = np.asarray(cal.ego_from_camera).reshape(4, 4)
    assert np.allclose(T[:3, 2], [1, 0, 0], atol=1e-9)  # camera z (optical axis) = ego forward
    assert np.allclose(T[:3, 0], [0, -1, 0], atol=1e-9)  # camera x = ego right
    f2 = mdnex.open_dataset(out).episode("scene-0002").frames()
    assert (~f2["has_image"]).sum() >= 1


def test_map_and_bev(converted):
    _, out, _ = converted
    e = mdnex.open_dataset(out).episode("scene-0001")
    mp = e.map()
    layers = set(mp["layer"])
    assert {"drivable_area", "lane_polygon", "lane_centerline", "lane_connector", "crosswalk", "walkway",
            "stop_line", "road_edge", "lane_divider", "road_divider", "traffic_light"} <= layers
    assert layers <= set(C.MAP_LAYERS)
    conn = mp[mp["layer"] == "lane_connector"]
    turn = [shapely.from_wkb(g) for g in conn["geometry_wkb"]]
    assert any(abs(g.length - np.pi / 2 * 5.25) < 0.05 for g in turn)
    assert all(len(x) == 1 for x in conn["entry_ids"])
    bev = e.bev([0])[0]
    assert bev[L["drivable_area"], 127, 127] == 1 and bev[L["lane_surface"], 127, 127] == 1
    assert bev[L["route"], :127, 127].all()
    assert bev[L["walkway"]].sum() > 0 and bev[L["lane_divider"]].sum() > 0


def test_explanations_map_to_frames(converted):
    _, out, _ = converted
    ex = mdnex.open_dataset(out).episode("scene-0001").explanations()
    assert ex["maneuver"].tolist() == ["cruise", "turn_left"]
    assert ex[["start_frame", "end_frame"]].values.tolist() == [[0, 30], [80, 105]]


def test_broken_scene_fails_alone_and_rerun_converts_only_it(tmp_path):
    data = write_dataroot(tmp_path / "nus")
    p = data / "can_bus" / "scene-0001_vehicle_monitor.json"
    good = p.read_bytes()
    p.write_bytes(good[: len(good) // 2])
    r = CliRunner().invoke(main, ["convert", "nuscenes", "--dataroot", str(data), "--out", str(tmp_path / "ds"), "-q"])
    assert r.exit_code == 1
    assert "1 failed" in r.output and "scene-0001" in r.output and "truncated" in r.output
    assert "Traceback" not in r.output
    ds = mdnex.open_dataset(tmp_path / "ds")
    assert list(ds.episodes["episode_id"]) == ["scene-0002"]
    p.write_bytes(good)
    r = CliRunner().invoke(main, ["convert", "nuscenes", "--dataroot", str(data), "--out", str(tmp_path / "ds"), "-q"])
    assert r.exit_code == 0, r.output
    assert "1 converted" in r.output and "1 already done" in r.output
    assert sorted(mdnex.open_dataset(tmp_path / "ds").episodes["episode_id"]) == ["scene-0001", "scene-0002"]


def test_windows_and_scene_selection(tmp_path):
    data = write_dataroot(tmp_path / "nus")
    s = convert_nuscenes(data, "v1.0-mini", tmp_path / "ds", scenes=["scene-0001"], window_s=5.0, stride_s=2.5)
    ds = mdnex.open_dataset(tmp_path / "ds")
    assert s.episodes_written == 3 and list(ds.episodes["episode_id"]) == [f"scene-0001-w0{k}" for k in range(3)]
    assert ds.episodes["log_id"].nunique() == 1 and ds.episodes["window_start_frame"].tolist() == [0, 25, 50]
    with pytest.raises(MdnexError, match="unknown scenes"):
        convert_nuscenes(data, "v1.0-mini", tmp_path / "ds2", scenes=["scene-9999"])


def test_missing_and_truncated_tables_are_one_line_errors(tmp_path):
    data = write_dataroot(tmp_path / "nus")
    (data / "v1.0-mini" / "instance.json").unlink()
    r = CliRunner().invoke(main, ["convert", "nuscenes", "--dataroot", str(data), "--out", str(tmp_path / "ds"), "-q"])
    assert r.exit_code != 0 and "instance.json" in r.output and "Traceback" not in r.output
    p = tmp_path / "t.json"
    p.write_text('[{"token": "a"}, {"token": "b", "x": [1, 2')
    with pytest.raises(MdnexError, match="truncated"):
        list(iter_records(p))
    p.write_text('[{"token": "a"} {"token": "b"}]')
    with pytest.raises(MdnexError, match="malformed"):
        list(iter_records(p))


def test_stream_reader_matches_json_at_any_chunk_size(tmp_path):
    rows = [{"token": f"t{i}", "v": [i, i * 0.5], "s": "x" * (i % 7)} for i in range(300)]
    p = tmp_path / "t.json"
    p.write_text(json.dumps(rows, indent=2))
    for chunk in (1, 7, 64, 1 << 20):
        assert list(iter_records(p, chunk_chars=chunk)) == rows
    p.write_text("[]")
    assert list(iter_records(p)) == []


def test_class_mapping():
    assert agent_class("vehicle.car") == "vehicle"
    assert agent_class("vehicle.emergency.police") == "vehicle"
    assert agent_class("vehicle.bus.bendy") == "bus" and agent_class("vehicle.trailer") == "truck"
    assert agent_class("human.pedestrian.construction_worker") == "pedestrian"
    assert agent_class("vehicle.bicycle") == "cyclist" and agent_class("vehicle.motorcycle") == "motorcyclist"
    assert agent_class("movable_object.trafficcone") == "traffic_cone"
    assert agent_class("movable_object.barrier") == "barrier" and agent_class("animal") == "animal"
    assert agent_class("movable_object.debris") == "other" and agent_class("static_object.bicycle_rack") == "other"
    assert agent_class("vehicles.car") == "other"


def test_arcline_discretisation_reaches_the_end_pose():
    r = 5.25
    path = {"start_pose": [10.0, 20.0, 0.0], "end_pose": [15.25, 25.25, np.pi / 2], "shape": "LSL", "radius": r,
            "segment_length": [np.pi / 2 * r, 0.0, 0.0]}
    pts = discretize_arcline(path, 0.5)
    assert np.allclose(pts[0], [10, 20]) and np.allclose(pts[-1], [15.25, 25.25], atol=1e-9)
    assert np.allclose(np.hypot(pts[:, 0] - 10, pts[:, 1] - 25.25), r)
    s_path = {"start_pose": [0, 0, np.pi], "end_pose": [-8, 0, np.pi], "shape": "RSR", "radius": 999.0,
              "segment_length": [0.0, 8.0, 0.0]}
    assert np.allclose(discretize_arcline(s_path)[-1], [-8, 0], atol=1e-9)


def test_two_workers_write_the_same_episodes(converted, tmp_path):
    data, out, _ = converted
    s = convert_nuscenes(data, "v1.0-mini", tmp_path / "ds", workers=2)
    assert s.converted == 2 and not s.failed
    a = mdnex.open_dataset(out).episodes.set_index("episode_id")["fingerprint"]
    b = mdnex.open_dataset(tmp_path / "ds").episodes.set_index("episode_id")["fingerprint"]
    assert a.to_dict() == b.to_dict()


def test_no_vehicle_monitor_and_test_split(tmp_path):
    data = write_dataroot(tmp_path / "nus", version="v1.0-test", n_scenes=1, duration_s=4.0)
    (data / "can_bus" / "scene-0001_vehicle_monitor.json").unlink()
    s = convert_nuscenes(data, "v1.0-test", tmp_path / "ds")
    assert s.converted == 1, s.failed
    ds = mdnex.open_dataset(tmp_path / "ds")
    row = ds.episodes.iloc[0]
    assert row["split"] == "test" and row["has_can"] and "no_vehicle_monitor" in row["tags"]
    f = ds.episode("scene-0001").frames()
    assert f["can_speed_mps"].isna().all() and f["can_steering_wheel_rad"].notna().sum() > 30
    assert f["can_interpolated"].all()


def test_a_malformed_record_fails_only_its_scene(tmp_path):
    data = write_dataroot(tmp_path / "nus")
    p = data / "v1.0-mini" / "sample_annotation.json"
    rows = json.loads(p.read_text())
    scene2 = {r["token"] for r in json.loads((data / "v1.0-mini" / "sample.json").read_text())
              if r["scene_token"] == json.loads((data / "v1.0-mini" / "scene.json").read_text())[1]["token"]}
    bad = next(r for r in rows if r["sample_token"] in scene2)
    bad["translation"] = [1.0, float("nan"), 0.0]
    p.write_text(json.dumps(rows))
    s = convert_nuscenes(data, "v1.0-mini", tmp_path / "ds")
    assert s.converted == 1 and list(s.failed) == ["scene-0002"]
    assert "malformed box" in s.failed["scene-0002"] and "sample_annotation.json" in s.failed["scene-0002"]
