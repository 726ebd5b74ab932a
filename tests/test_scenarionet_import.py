"""ScenarioNet import: real SD files (nuScenes- and Waymo-derived), ego swap fix, validation."""

from __future__ import annotations

import json
import pickle
import shutil
from collections import Counter

import numpy as np
import pytest

from mdnex.converters.scenarionet.unpickle import load

FILES = {"0061": "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0061.pkl",
         "0103": "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0103.pkl",
         "waymo": "overpass/sd_waymo_v1.2_eb4b91b10ca94ff2.pkl"}


@pytest.fixture(scope="module")
def logs(realdata):
    from mdnex.converters.scenarionet.importer import scenario_to_source_log

    out = {}
    for k, rel in FILES.items():
        p = realdata / "scenarionet" / rel
        out[k] = (load(p), scenario_to_source_log(load(p), str(p), str(p)))
    return out


def test_counts(logs):
    sd, _ = logs["0061"]
    assert sd["length"] == 191 and len(sd["tracks"]) == 226
    assert Counter(t["type"] for t in sd["tracks"].values()) == {
        "PEDESTRIAN": 60, "TRAFFIC_CONE": 71, "VEHICLE": 24, "TRAFFIC_BARRIER": 65, "CYCLIST": 6}
    assert len(sd["map_features"]) == 586 and len(sd["dynamic_map_states"]) == 0
    sd, _ = logs["0103"]
    assert sd["length"] == 196 and len(sd["tracks"]) == 122 and len(sd["map_features"]) == 513
    sd, _ = logs["waymo"]
    assert sd["length"] == 199 and len(sd["tracks"]) == 45 and len(sd["map_features"]) == 209
    assert len(sd["dynamic_map_states"]) == 14


def test_ego_swap_fixed_only_for_nuscenes(logs):
    for k in ("0061", "0103"):
        log = logs[k][1]
        assert (log.vehicle.length_m, log.vehicle.width_m) == pytest.approx((4.08, 1.73), abs=1e-3)
        fix = log.lineage["ego_size_fix"]
        assert fix["from_length_width_m"] == pytest.approx([1.73, 4.08], abs=1e-3)
        assert log.lineage["ego_reference"].startswith("nuScenes ego pose")
    w = logs["waymo"][1]
    assert "ego_size_fix" not in w.lineage
    assert (w.vehicle.length_m, w.vehicle.width_m) == pytest.approx((5.286, 2.332), abs=1e-3)


def test_classes_map_and_signals(logs):
    log = logs["0061"][1]
    cls = set(log.agents["agent_class"])
    assert {"barrier", "traffic_cone", "pedestrian", "vehicle", "truck", "bus", "motorcyclist", "cyclist"} == cls
    assert "movable_object.trafficcone" in set(log.agents["source_class"])
    layers = Counter(log.map_elements["layer"])
    assert layers["lane_centerline"] == 460 and layers["lane_polygon"] == 213
    # the 29 solid white lines are the drivable-area boundary: road edges enclosing 5 drivable polygons
    assert layers["lane_divider"] == 72 and layers["road_edge"] == 29 and layers["road_divider"] == 25
    assert layers["drivable_area"] == 5
    cons = log.agents.loc[log.agents["source_class"] == "vehicle.construction", "agent_class"]
    assert cons.nunique() == 1 and cons.iloc[0] == "truck"                 # as the native nuScenes converter
    assert log.map_elements.loc[log.map_elements.layer == "lane_centerline", "speed_limit_mps"].isna().all()
    w = logs["waymo"][1]
    wl = Counter(w.map_elements["layer"])
    assert wl["lane_centerline"] == 107 - 5 and w.lineage["map_features"]["skipped"] == 5  # 5 one-point lanes
    assert wl["road_edge"] == 33 and wl["crosswalk"] == 5
    assert wl["driveway"] == 9 and wl["speed_bump"] == 1 and wl["stop_sign"] == 1
    assert wl["lane_divider"] == 45 and wl["road_divider"] == 8
    assert wl["lane_polygon"] == 102 and w.lineage["map_features"]["lane_polygons_derived"] == 102
    assert w.signals["lane_id"].nunique() == 14
    assert Counter(w.signals["state"]) == {"green": 780, "red": 414 + 60, "unknown": 237}


@pytest.mark.parametrize("key,path_m,turn_rad", [("0061", 91.9, 1.715), ("0103", 118.7, -0.208),
                                                 ("waymo", 59.4, 0.031)])
def test_paths_and_turns(logs, key, path_m, turn_rad):
    log = logs[key][1]
    g = log.ego_global
    # scene-0061 and -0103 have an irregular tail (README); a 1 % band covers it.
    assert np.hypot(np.diff(g[:, 0]), np.diff(g[:, 1])).sum() == pytest.approx(path_m, rel=0.01)
    assert np.unwrap(g[:, 3])[-1] - g[0, 3] == pytest.approx(turn_rad, abs=0.01)
    assert np.all(np.diff(log.timestamps_us) == 100_000)


def test_folder_with_summary_and_mapping_converts_and_validates(realdata, tmp_path):
    import mdnex
    from mdnex.converters.scenarionet.importer import convert_scenarionet
    from mdnex.io.validate import validate_dataset

    root = tmp_path / "sn"
    (root / "part_a").mkdir(parents=True)
    (root / "part_b").mkdir()
    shutil.copy(realdata / "scenarionet" / FILES["0103"], root / "part_a")
    shutil.copy(realdata / "scenarionet" / FILES["waymo"], root / "part_b")
    names = {FILES["0103"].split("/")[1]: "part_a", FILES["waymo"].split("/")[1]: "part_b"}
    (root / "dataset_summary.pkl").write_bytes(pickle.dumps({n: {"id": n} for n in names}))
    (root / "dataset_mapping.pkl").write_bytes(pickle.dumps(names))
    s = convert_scenarionet(root, tmp_path / "ds")
    assert s.failed == {} and s.episodes_written == 2
    assert validate_dataset(tmp_path / "ds") == []
    ds = mdnex.open_dataset(tmp_path / "ds")
    eps = ds.episodes.set_index("episode_id")
    assert set(eps.index) == {"sn-nuscenes-scene-0103", "sn-waymo-eb4b91b10ca94ff2"}
    assert eps.loc["sn-nuscenes-scene-0103", "vehicle_length_m"] == pytest.approx(4.08)
    assert eps.loc["sn-waymo-eb4b91b10ca94ff2", "has_traffic_lights"]
    assert eps.loc["sn-nuscenes-scene-0103", "location"] == "boston-seaport"
    assert json.loads(eps.loc["sn-nuscenes-scene-0103", "lineage_json"])["ego_size_fix"]


def test_malicious_file_in_folder_fails_alone(realdata, tmp_path):
    import os

    from click.testing import CliRunner

    from mdnex.cli import main

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    root = tmp_path / "sn"
    root.mkdir()
    shutil.copy(realdata / "scenarionet" / FILES["waymo"], root)
    (root / "sd_evil.pkl").write_bytes(pickle.dumps({"metadata": Evil()}))
    r = CliRunner().invoke(main, ["convert", "scenarionet", "--input", str(root), "--out", str(tmp_path / "ds"), "-q"])
    assert r.exit_code == 1 and "not allowed" in r.output and "2 items, 1 converted" in r.output
    assert not (tmp_path / "pwned").exists()
