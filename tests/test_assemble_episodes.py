"""The shared episode assembler: frames, windows, transforms, map crop, BEV, signals, camera, CAN."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import shapely
from shapely.geometry import LineString, Point, box

import mdnex
from mdnex import constants as C
from mdnex.converters.assemble import SourceLog, assemble_episodes
from mdnex.errors import MdnexError
from mdnex.format import schema as S
from mdnex.format.bev import decode_bev
from mdnex.format.records import VehicleSpec
from mdnex.io.writer import DatasetWriter
from mdnex.raster.region import RegionRaster

L = {name: k for k, name in enumerate(C.BEV_LAYERS)}
YAW = 0.7
N = 200


def _log(**over) -> SourceLog:
    t = 1_500_000_000_000_000 + np.arange(N, dtype=np.int64) * 100_000
    s = np.linspace(0.0, 100.0, N)
    c, sn = np.cos(YAW), np.sin(YAW)
    gx, gy = 600 + s * c, 1300 + s * sn
    ego = np.column_stack([gx, gy, np.full(N, 2.0), np.full(N, YAW)])
    def along(d, off=0.0):
        return (600 + d * c - off * sn, 1300 + d * sn + off * c)
    lane = LineString([along(-60), along(250)])
    far = box(5000, 5000, 5010, 5010)
    me = pd.DataFrame({"element_id": ["lane1", "da", "far", "sign"],
                       "layer": ["lane_centerline", "drivable_area", "walkway", "stop_sign"],
                       "source_id": ["lane1", "da", "far", "sign"],
                       "geometry": [lane, lane.buffer(6.0), far, Point(*along(5, 3))]})
    ag = pd.DataFrame({"frame_index": np.arange(N, dtype=np.int32), "track_id": "car1", "agent_class": "vehicle",
                       "source_class": "vehicle.car", "x_m": gx + 10 * c, "y_m": gy + 10 * sn, "z_m": 2.5,
                       "yaw_rad": YAW, "length_m": 4.5, "width_m": 2.0, "height_m": 1.5,
                       "vx_mps": 5 * c, "vy_mps": 5 * sn, "valid": True, "interpolated": False})
    stop = along(60)
    sig = pd.DataFrame({"frame_index": np.arange(N, dtype=np.int32), "lane_id": "lane1",
                        "state": np.where(np.arange(N) < 100, "red", "green"),
                        "stop_x_m": stop[0], "stop_y_m": stop[1]})
    cam_fi = np.arange(0, N, 2, dtype=np.int32)
    cam = pd.DataFrame({"frame_index": cam_fi, "timestamp_us": t[cam_fi] + 12_000,
                        "source_file": [f"samples/CAM_FRONT/x__{v}.jpg" for v in t[cam_fi]],
                        "jpeg": [b"\xff\xd8fake%d" % i for i in cam_fi]})
    can = pd.DataFrame({"frame_index": np.arange(0, N, dtype=np.int32), "can_speed_mps": np.full(N, 5.0),
                        "can_steering_wheel_rad": np.full(N, 0.1), "can_left_signal": np.arange(N) > 150,
                        "can_interpolated": True})
    ex = pd.DataFrame({"start_us": [t[10], t[190], t[0] - 10**9], "end_us": [t[40], t[199] + 10**9, t[0] - 1],
                       "maneuver": ["stop", "accelerate", "gone"], "action": ["a", "b", "c"],
                       "justification": ["j1", "j2", "j3"]})
    kw = dict(source="nuscenes", source_dataset="v1.0-synth", source_id="scene-0007", log_id="log-7",
              location="singapore-onenorth", timestamps_us=t, ego_global=ego, vehicle=VehicleSpec(),
              map_elements=me, agents=ag, signals=sig, camera=cam, can=can, explanations=ex,
              pose_interpolated=np.arange(N) % 50 == 0, tags=("synthetic",), source_files=("a.json",))
    kw.update(over)
    return SourceLog(**kw)


def test_single_episode_tables_conform_and_are_local():
    (ep,) = assemble_episodes(_log())
    assert ep.meta.episode_id == "scene-0007" and ep.meta.window_start_frame == 0 and ep.meta.has_can
    assert ep.meta.origin.x_m == 600 and ep.meta.origin.yaw_rad == pytest.approx(YAW)
    tables = {k: S.conform(v, S.EPISODE_SCHEMAS[k], k) for k, v in ep.tables.items()}
    fr = tables["frames"].to_pandas()
    assert len(fr) == N and np.allclose(fr["y_m"], 0, atol=1e-9) and np.allclose(fr["yaw_rad"], 0, atol=1e-9)
    assert fr["x_m"].iloc[-1] == pytest.approx(100.0)
    assert np.allclose(fr["z_m"], 0.0) and fr["pose_interpolated"].sum() == 4
    ag = tables["agents"].to_pandas()
    assert np.allclose(ag["x_m"] - fr["x_m"], 10.0) and np.allclose(ag["y_m"], 0, atol=1e-9)
    assert np.allclose(ag["vx_mps"], 5.0) and np.allclose(ag["vy_mps"], 0, atol=1e-9)
    assert np.allclose(ag["z_m"], 0.5) and np.allclose(ag["yaw_rad"], 0, atol=1e-9)
    assert fr["has_image"].sum() == 100 and set(fr.loc[fr["has_image"], "image_offset_us"]) == {12_000}
    assert fr.loc[~fr["has_image"], "image_offset_us"].isna().all()
    assert fr["can_speed_mps"].eq(5.0).all() and fr["can_left_signal"].sum() == N - 151
    assert fr["can_brake"].isna().all() and fr["can_interpolated"].all()
    mp = tables["map"].to_pandas()
    assert sorted(mp["element_id"]) == ["da", "lane1", "sign"]  # the far walkway is outside footprint + 50 m
    lane = shapely.from_wkb(mp.set_index("element_id").loc["lane1", "geometry_wkb"])
    assert lane.coords[0] == pytest.approx((-60.0, 0.0), abs=1e-9)
    sg = tables["signals"].to_pandas()
    assert sg["stop_x_m"].iloc[0] == pytest.approx(60.0) and sg["stop_y_m"].iloc[0] == pytest.approx(0.0, abs=1e-9)
    exp = tables["explanations"].to_pandas()
    assert exp[["start_frame", "end_frame"]].values.tolist() == [[10, 40], [190, 199]]
    assert tables["camera"].num_rows == 100


def test_bev_is_the_region_crop_at_the_logged_pose_with_signal_states():
    (ep,) = assemble_episodes(_log())
    region = RegionRaster.from_arrays(ep.region)
    fr = ep.tables["frames"]
    bev = ep.tables["bev"].to_pandas()
    assert len(bev) == N
    for t in (0, 55, 99, 120):
        stored = decode_bev(bev["bev"].iloc[t])
        st = {"lane1": "red" if t < 100 else "green"}
        assert np.array_equal(stored, region.crop(fr["x_m"].iloc[t], fr["y_m"].iloc[t], fr["yaw_rad"].iloc[t], st))
    # frame 55: ego at 27.6 m, stop bar 60 m -> out of view; frame 99 (49.7 m) red bar 10 m ahead; 120 green
    assert decode_bev(bev["bev"].iloc[99])[L["signal_red"], 20:40, 110:145].sum() > 0
    g = decode_bev(bev["bev"].iloc[120])
    assert g[L["signal_green"]].sum() > 0 and g[L["signal_red"]].sum() == 0
    first = decode_bev(bev["bev"].iloc[0])
    assert first[L["drivable_area"], 127, 127] == 1 and first[L["route"], :127, 127].all()
    assert first[L["stop_sign"], 127 - 50, 127 - 30] == 1


def test_windows_have_own_origins_and_shared_log_id():
    eps = assemble_episodes(_log(), window_s=8.0, stride_s=4.0)
    # 81-frame windows every 40 frames in 200 frames: starts 0, 40, 80 (120 + 81 > 200)
    assert [e.meta.episode_id for e in eps] == ["scene-0007-w00", "scene-0007-w01", "scene-0007-w02"]
    for k, e in enumerate(eps):
        fr = e.tables["frames"]
        assert len(fr) == 81 and e.meta.window_start_frame == 40 * k and e.meta.log_id == "log-7"
        assert fr["x_m"].iloc[0] == 0.0 and fr["frame_index"].tolist() == list(range(81))
        assert e.tables["agents"]["frame_index"].max() == 80
        assert e.meta.start_timestamp_us == 1_500_000_000_000_000 + 40 * k * 100_000
    assert eps[1].meta.origin.x_m == pytest.approx(600 + 40 * 100 / 199 * np.cos(YAW))
    assert assemble_episodes(_log(), window_s=30.0) == []


def test_minimal_log_and_writer_roundtrip(tmp_path):
    log = _log(agents=None, signals=None, camera=None, can=None, explanations=None, map_elements=None,
               source_id="bare-0007")
    (ep,) = assemble_episodes(log)
    assert not ep.meta.has_can
    w = DatasetWriter(tmp_path / "ds", "test")
    w.write_item("bare", [ep])  # no map, agents, camera or CAN: typed empty tables
    w.write_item("scene-0007", assemble_episodes(_log(source_id="scene-0007")))
    w.finalize()
    ds = mdnex.open_dataset(tmp_path / "ds")
    bare = ds.episode("bare-0007")
    assert len(bare.map()) == 0 and len(bare.agents()) == 0 and bare.bev([0]).shape[0] == 1
    e = ds.episode("scene-0007")
    bev = e.bev([0, 120])
    assert bev.shape == (2, len(C.BEV_LAYERS), 256, 256)
    reg = RegionRaster.from_arrays(e.region())
    fr = e.frames()
    assert np.array_equal(bev[1], reg.crop(fr["x_m"][120], fr["y_m"][120], fr["yaw_rad"][120], {"lane1": "green"}))
    assert e.camera_jpeg([0])[0] == b"\xff\xd8fake0"


@pytest.mark.parametrize("bad, match", [
    (dict(timestamps_us=np.arange(N, dtype=np.int64) * 50_000), "10 Hz"),
    (dict(ego_global=np.full((N, 4), np.nan)), "non-finite"),
    (dict(ego_global=np.zeros((N, 3))), r"\(200, 4\)"),
    (dict(map_elements=pd.DataFrame({"element_id": ["a"], "layer": ["moon"], "geometry": [Point(0, 0)]})),
     "unknown layers"),
])
def test_bad_logs_raise_one_line_errors(bad, match):
    with pytest.raises(MdnexError, match=match) as err:
        _log(**bad)
    assert "scene-0007" in str(err.value) and "\n" not in str(err.value)
