"""ScenarioNet import gaps found by an independent decode: class map, drivable area, source_id,
CAN clock skew, pose jumps. Each case runs on a small SD scenario dict written by the test
(the layout ScenarioNet's nuScenes converter writes); the real-data checks read the shared folder."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import shapely

import mdnex
from mdnex import constants as C
from mdnex.converters.scenarionet.importer import convert_scenarionet, scenario_to_source_log
from mdnex.converters.scenarionet.unpickle import load

NUSCENES_FILES = ("nuscenes_0/sd_nuscenes_v1.0-mini_scene-0061.pkl", "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0103.pkl")
DRIVABLE_BIT = C.BEV_LAYERS.index("drivable_area")


# --- a generated nuScenes-derived SD scenario ---------------------------------------------------
def _state(xy: np.ndarray, yaw: np.ndarray, size: tuple[float, float, float]) -> dict:
    T = len(xy)
    return {"position": np.column_stack([xy, np.zeros(T)]), "heading": np.asarray(yaw, float),
            "velocity": np.zeros((T, 2)), "valid": np.ones(T), "length": np.full((T, 1), size[0]),
            "width": np.full((T, 1), size[1]), "height": np.full((T, 1), size[2])}


def straight_ego(T: int = 191, speed_mps: float = 5.0, y_m: float = -3.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) positions and (T,) yaw of a drive along +x at ``speed_mps`` on the 0.1 s grid."""
    x = np.arange(T) * speed_mps * 0.1
    return np.column_stack([x, np.full(T, y_m)]), np.zeros(T)


def sd_scene(ego_xy: np.ndarray, ego_yaw: np.ndarray, name: str = "scene-9001", tracks: dict | None = None,
             features: dict | None = None) -> dict:
    """An SD dict as ScenarioNet writes it from nuScenes (ego size swapped, float64 valid, (T, 1) sizes)."""
    T = len(ego_xy)
    tr = {"ego": {"type": "VEHICLE", "state": _state(ego_xy, ego_yaw, (1.73, 4.08, 1.56)),
                  "metadata": {"type": "vehicle.car", "object_id": "ego", "track_length": T}}}
    tr.update(tracks or {})
    return {"id": name, "version": "nuscenesv1.0-mini", "length": T,
            "metadata": {"dataset": "nuscenes", "map": "singapore-onenorth", "coordinate": "right-handed",
                         "scenario_id": name, "id": name, "sample_rate": 0.1, "ts": np.arange(T) * 0.1,
                         "sdc_id": "ego"},
            "tracks": tr, "dynamic_map_states": {}, "map_features": road_features() if features is None else features}


def parked(category: str, sd_type: str, x: float, y: float, T: int = 191) -> dict:
    xy = np.tile([x, y], (T, 1)).astype(float)
    return {"type": sd_type, "state": _state(xy, np.zeros(T), (6.0, 2.5, 3.0)),
            "metadata": {"type": category, "object_id": category, "track_length": T}}


ROAD = (-30.0, 130.0, 6.0)
"""The generated road: x from -30 to 130 m, 6 m either side of y = 0."""
ISLAND = [[40.0, 1.0], [60.0, 1.0], [60.0, 3.0], [40.0, 3.0], [40.0, 1.0]]


def road_features(lane_polygon_to_x: float = 40.0) -> dict:
    """A straight road whose drivable boundary is two solid white rings (outer edge, an island),
    with one lane whose polygon covers only the first stretch (as nuScenes lane polygons end at junctions)."""
    x0, x1, h = ROAD
    outer = np.array([[x0, -h], [x1, -h], [x1, h], [x0, h], [x0, -h]])
    return {
        "lane_a": {"type": "LANE_SURFACE_STREET", "polyline": [(x, -3.0, 0.0) for x in np.arange(x0, x1 + 1, 1.0)],
                   "polygon": [[x0, -4.5], [lane_polygon_to_x, -4.5], [lane_polygon_to_x, -1.5], [x0, -1.5]],
                   "speed_limit_kmh": 100},
        "boundary_0": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": outer},
        "boundary_1": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.array(ISLAND)},
        "div_0": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": [[x0, 0.0], [x1, 0.0]]},
        "yellow_0": {"type": "ROAD_LINE_SOLID_SINGLE_YELLOW", "polyline": [[x0, 5.0], [x1, 5.0]]},
    }


def write_folder(root, scenes: list[dict]):
    root.mkdir(parents=True)
    for sd in scenes:
        (root / f"sd_nuscenes_v1.0-mini_{sd['id']}.pkl").write_bytes(pickle.dumps(sd))
    return root


# --- 2. one object, one class -------------------------------------------------------------------
CATEGORIES = {"vehicle.construction": "truck", "vehicle.trailer": "truck", "vehicle.truck": "truck",
              "vehicle.car": "vehicle", "vehicle.bus.rigid": "bus", "vehicle.bicycle": "cyclist",
              "human.pedestrian.construction_worker": "pedestrian", "movable_object.trafficcone": "traffic_cone"}
SD_TYPES = {"vehicle.bicycle": "CYCLIST", "human.pedestrian.construction_worker": "PEDESTRIAN",
            "movable_object.trafficcone": "TRAFFIC_CONE"}


def test_shared_class_map():
    from mdnex.converters.nuscenes import classes, scene

    assert scene.agent_class is classes.agent_class                     # the native converter's map
    for cat, cls in CATEGORIES.items():
        assert classes.agent_class(cat) == cls, cat
    assert classes.agent_class("movable_object.debris") == "other"


def test_construction_and_trailer_are_trucks_through_scenarionet():
    xy, yaw = straight_ego()
    tracks = {cat: parked(cat, SD_TYPES.get(cat, "VEHICLE"), 10.0 + 8 * k, 3.0) for k, cat in enumerate(CATEGORIES)}
    log = scenario_to_source_log(sd_scene(xy, yaw, tracks=tracks), "generated")
    got = log.agents.groupby("source_class")["agent_class"].first().to_dict()
    assert got == CATEGORIES


def test_both_converters_give_one_class(tmp_path):
    """The same two nuScenes categories through the native converter and the ScenarioNet importer."""
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.converters.nuscenes.minimal import write_dataroot

    data = write_dataroot(tmp_path / "nus", n_scenes=1)
    table = data / "v1.0-mini"
    cats = json.loads((table / "category.json").read_text())
    inst = json.loads((table / "instance.json").read_text())
    by_name = {c["name"]: c["token"] for c in cats}
    new = {"vehicle.car": "vehicle.construction", "movable_object.trafficcone": "vehicle.trailer"}
    for old, name in new.items():
        cats.append({"token": f"tok-{name}", "name": name, "description": name})
        for r in inst:
            if r["category_token"] == by_name[old]:
                r["category_token"] = f"tok-{name}"
    (table / "category.json").write_text(json.dumps(cats))
    (table / "instance.json").write_text(json.dumps(inst))
    assert convert_nuscenes(data, "v1.0-mini", tmp_path / "ds").converted == 1
    ds = mdnex.open_dataset(tmp_path / "ds")
    native = ds.episode(ds.episode_ids()[0]).table("agents").to_pandas()
    native = native.groupby("source_class")["agent_class"].first().to_dict()

    xy, yaw = straight_ego()
    tracks = {c: parked(c, "VEHICLE", 10.0 + 10 * k, 3.0) for k, c in enumerate(new.values())}
    sn = scenario_to_source_log(sd_scene(xy, yaw, tracks=tracks), "generated").agents
    sn = sn.groupby("source_class")["agent_class"].first().to_dict()
    assert native["vehicle.construction"] == sn["vehicle.construction"] == "truck"
    assert native["vehicle.trailer"] == sn["vehicle.trailer"] == "truck"


# --- 3. drivable area from the boundary rings -----------------------------------------------------
def _drivable(log) -> shapely.Geometry:
    m = log.map_elements
    return shapely.union_all(m.loc[m["layer"] == "drivable_area", "geometry"].to_numpy())


def test_solid_white_boundaries_become_road_edges_and_drivable_area():
    from mdnex.converters.assemble import assemble_episodes
    from mdnex.format.bev import decode_bev

    xy, yaw = straight_ego()      # drives to x = 95 m; the lane polygon stops at x = 40 m
    log = scenario_to_source_log(sd_scene(xy, yaw), "generated")
    m = log.map_elements
    edges = m[m["layer"] == "road_edge"]
    assert set(edges["element_id"]) == {"boundary_0", "boundary_1"}
    assert set(m.loc[m["layer"] == "lane_divider", "element_id"]) == {"div_0"}
    assert set(m.loc[m["layer"] == "road_divider", "element_id"]) == {"yellow_0"}
    da = _drivable(log)
    assert da.area == pytest.approx(160 * 12 - 20 * 2)                     # the road minus the island
    assert not da.contains(shapely.Point(50.0, 2.0)) and da.contains(shapely.Point(50.0, -3.0))
    assert set(m.loc[m["layer"] == "drivable_area", "source_id"]) == {"boundary_0"}
    assert shapely.contains(da, shapely.points(log.ego_global[:, :2])).all()
    # the BEV drivable layer under the rear axle, every frame
    ep = assemble_episodes(log)[0]
    bev = np.stack([decode_bev(b.as_py()) for b in ep.tables["bev"].column("bev")])
    assert bev[:, DRIVABLE_BIT, 127, 127].all()


def test_drivable_area_covers_the_real_nuscenes_ego_paths(realdata):
    for rel in NUSCENES_FILES:
        p = realdata / "scenarionet" / rel
        log = scenario_to_source_log(load(p), str(p), str(p))
        share = shapely.contains(_drivable(log), shapely.points(log.ego_global[:, :2])).mean()
        assert share >= 0.99, (rel, share)


# --- 4. source_id is the scenario id ----------------------------------------------------------------
@pytest.mark.parametrize("window_s", [None, 8.0])
def test_source_id_is_the_scenario_id(tmp_path, window_s):
    xy, yaw = straight_ego()
    root = write_folder(tmp_path / "sn", [sd_scene(xy, yaw, name="scene-9001")])
    s = convert_scenarionet(root, tmp_path / "ds", window_s=window_s)
    assert s.failed == {}
    eps = mdnex.open_dataset(tmp_path / "ds").episodes
    want = ["sn-nuscenes-scene-9001"] if window_s is None else [f"sn-nuscenes-scene-9001-w0{k}" for k in (0, 1)]
    assert sorted(eps["episode_id"]) == want
    assert set(eps["source_id"]) == {"scene-9001"} and set(eps["log_id"]) == {"scene-9001"}


# --- 5. CAN clock skew --------------------------------------------------------------------------
CAN_STEP_S = 0.102


def _truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An accelerating left curve: speed 4 + 0.25 t m/s on an 80 m radius. Returns ((N, 2), (N,))."""
    s, r = 4.0 * t + 0.125 * t ** 2, 80.0
    th = s / r
    return np.column_stack([r * np.sin(th), r * (1 - np.cos(th))]), th


def can_clock_ego(T: int = 191, n_can: int = 188) -> tuple[np.ndarray, np.ndarray]:
    """The ego as ScenarioNet writes it: CAN pose j (at j x 102 ms) in slot j for j < n_can; the tail
    slots keep ego poses interpolated between the 2 Hz keyframes on the agents' 0.1 s grid."""
    xy, yaw = _truth(np.arange(n_can) * CAN_STEP_S)
    tail_t = np.arange(n_can, T) * 0.1
    kf = np.arange(0, T, 5) * 0.1
    kxy, kyaw = _truth(kf)
    txy = np.column_stack([np.interp(tail_t, kf, kxy[:, k]) for k in (0, 1)])
    return np.vstack([xy, txy]), np.r_[yaw, np.interp(tail_t, kf, kyaw)]


def test_ego_on_a_102_ms_clock_is_realigned():
    xy, yaw = can_clock_ego()
    ts = np.arange(len(xy)) * 0.1
    true_xy, true_yaw = _truth(ts)
    before = np.hypot(*(xy - true_xy).T).max()
    assert before > 1.0                                                    # the drift the fix removes
    log = scenario_to_source_log(sd_scene(xy, yaw), "generated")
    err = np.hypot(*(log.ego_global[:, :2] - true_xy).T)
    assert err.max() < 0.05
    assert np.abs(np.unwrap(log.ego_global[:, 3]) - true_yaw).max() < 2e-3
    rep = log.lineage["ego_clock"]
    assert rep["realigned"] and rep["can_step_s"] == pytest.approx(CAN_STEP_S, abs=2e-4)
    assert rep["tail_frames"] == [188, 189, 190] and rep["drift_before_max_m"] == pytest.approx(before, rel=0.05)
    assert "ego_clock_realigned" in log.tags and "implausible_motion" not in log.tags


def test_ego_on_the_agent_clock_is_left_alone():
    xy, yaw = straight_ego()
    log = scenario_to_source_log(sd_scene(xy, yaw), "generated")
    assert np.allclose(log.ego_global[:, :2], xy)
    assert not log.lineage["ego_clock"]["realigned"] and "ego_clock_realigned" not in log.tags


def test_ego_reversing_at_the_end_is_not_a_can_tail():
    xy, yaw = straight_ego()
    xy[180:, 0] = xy[180, 0] - 0.2 * np.arange(1, 12)                    # backs up 0.2 m per step
    log = scenario_to_source_log(sd_scene(xy, yaw), "generated")
    assert np.allclose(log.ego_global[:, :2], xy) and not log.lineage["ego_clock"]["realigned"]


def test_real_nuscenes_can_clock(realdata):
    """scene-0061's CAN meta: pose messages from 0.017 to 19.156 s after the first keyframe, 938 of them,
    so every 5th is 102.13 ms apart in real time. The measured step is in units of the agents' slots
    (nominal 0.1 s, really a fifth of a keyframe interval); both must put the last keyframe (slot 190)
    inside the CAN span."""
    can_step_real_s = 5 * 19.139252 / 937
    p = realdata / "scenarionet" / NUSCENES_FILES[0]
    rep = scenario_to_source_log(load(p), str(p), str(p)).lineage["ego_clock"]
    assert rep["realigned"] and rep["tail_frames"] == [188, 189, 190]
    assert 0.1005 < rep["can_step_s"] < 0.1025 and np.ptp(rep["estimates_s"]) < 1e-4
    last_keyframe_s = 190 * 0.1 * can_step_real_s / rep["can_step_s"]
    assert 19.0 < last_keyframe_s < 19.157
    assert rep["drift_before_max_m"] > 0.5 and rep["tail_residual_after_max_m"] < 0.05
    p = realdata / "scenarionet" / NUSCENES_FILES[1]
    rep = scenario_to_source_log(load(p), str(p), str(p)).lineage["ego_clock"]
    assert rep["realigned"] and rep["tail_frames"] == [194, 195] and rep["drift_before_max_m"] > 1.0
    assert rep["tail_residual_after_max_m"] < 0.05


# --- 6. pose jumps --------------------------------------------------------------------------------
def jumping_ego(jump_frame: int = 100, jump_m: float = 1.9) -> tuple[np.ndarray, np.ndarray]:
    xy, yaw = straight_ego()
    xy[jump_frame:, 0] += jump_m
    return xy, yaw


def test_one_step_jump_is_tagged_and_named():
    from mdnex.converters import plausibility

    xy, yaw = jumping_ego()
    log = scenario_to_source_log(sd_scene(xy, yaw), "generated")
    assert "implausible_motion" in log.tags
    rep = log.lineage["plausibility"]
    assert rep["first_frame"] == 100 and 100 in rep["frames"] and rep["accel"][0] == 100
    assert rep["max_accel_mps2"] > plausibility.MAX_ACCEL_MPS2
    smooth = scenario_to_source_log(sd_scene(*straight_ego()), "generated")
    assert "implausible_motion" not in smooth.tags and smooth.lineage["plausibility"]["frames"] == []


def test_jump_tags_only_the_window_that_holds_it(tmp_path):
    root = write_folder(tmp_path / "sn", [sd_scene(*jumping_ego(jump_frame=100), name="scene-9002")])
    convert_scenarionet(root, tmp_path / "ds", window_s=8.0)               # windows [0, 81) and [80, 161)
    eps = mdnex.open_dataset(tmp_path / "ds").episodes.set_index("episode_id")
    assert "implausible_motion" not in eps.loc["sn-nuscenes-scene-9002-w00", "tags"]
    assert "implausible_motion" in eps.loc["sn-nuscenes-scene-9002-w01", "tags"]


def test_real_scenarionet_logs_are_plausible_after_realignment(realdata):
    for rel in NUSCENES_FILES + ("overpass/sd_waymo_v1.2_eb4b91b10ca94ff2.pkl",):
        p = realdata / "scenarionet" / rel
        log = scenario_to_source_log(load(p), str(p), str(p))
        assert "implausible_motion" not in log.tags, (rel, log.lineage["plausibility"])


def test_preset_excludes_implausible_motion_and_card_counts_them(tmp_path):
    from test_subset_data import tiny_episode

    from mdnex.io.writer import DatasetWriter
    from mdnex.subset.presets import build_preset

    w = DatasetWriter(tmp_path / "src", command="test")
    for li in range(8):
        src = "nuscenes" if li % 2 else "waymo"
        log = f"{src}-log{li}"
        tags = ("implausible_motion",) if li in (1, 2, 5) else ()
        w.write_item(log, [tiny_episode(f"{log}-w{k}", src, log, "town", 500.0 * li, 0.0, tags=tags if k else ())
                           for k in range(2)])
    w.finalize()
    m = build_preset([tmp_path / "src"], tmp_path / "nw", min_test_episodes=4)
    eps = mdnex.open_dataset(tmp_path / "nw").episodes
    assert len(eps) == 16 - 3 and not any("implausible_motion" in list(t) for t in eps["tags"])
    assert (eps["split"] == "test").sum() >= 4
    assert m["subset"]["excluded_by_tag"] == {"implausible_motion": 3}
    card = (tmp_path / "nw" / "README.md").read_text()
    assert "excluded_by_tag:\n    implausible_motion: 3" in card
    assert "Excluded by tag `implausible_motion`: 3 episodes" in card
