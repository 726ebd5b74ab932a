"""The synthetic dataroot opened by the real nuScenes devkit (separate venv, driven via subprocess)."""

from __future__ import annotations

import json
import subprocess
import textwrap

import pytest

from mdnex.synth.run import SynthConfig, synthesize

SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from nuscenes.nuscenes import NuScenes
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.map_expansion.bitmap import BitMap
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    root = sys.argv[1]
    nusc = NuScenes(version="v1.0-synth", dataroot=root, verbose=False)
    out = {"scenes": [], "maps": {}}
    can = NuScenesCanBus(dataroot=root)
    for scene in nusc.scene:
        log = nusc.get("log", scene["log_token"])
        sample = nusc.get("sample", scene["first_sample_token"])
        n_ann, cats = 0, set()
        tok = scene["first_sample_token"]
        while tok:
            s = nusc.get("sample", tok)
            n_ann += len(s["anns"])
            cats |= {nusc.get("sample_annotation", a)["category_name"] for a in s["anns"]}
            tok = s["next"]
        cam = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
        path, boxes, K = nusc.get_sample_data(cam["token"])
        ep = nusc.get("ego_pose", cam["ego_pose_token"])
        vm = can.get_messages(scene["name"], "vehicle_monitor")
        pose = can.get_messages(scene["name"], "pose")
        steer = can.get_messages(scene["name"], "steeranglefeedback")
        route, poses = can.get_pose_and_route(scene["name"], print_warnings=False)
        out["scenes"].append({
            "name": scene["name"], "location": log["location"], "samples": scene["nbr_samples"],
            "annotations": n_ann, "categories": sorted(cats), "boxes_in_first_cam": len(boxes),
            "K": np.asarray(K).tolist(), "ego_xy": ep["translation"][:2], "n_vm": len(vm), "n_pose": len(pose),
            "n_steer": len(steer), "route_gap_m": float(np.min(np.linalg.norm(route[None] - poses[:, None], axis=2),
                                                               axis=1).max())})
        loc = log["location"]
        if loc not in out["maps"]:
            m = NuScenesMap(dataroot=root, map_name=loc)
            x, y = ep["translation"][:2]
            lane = m.get_closest_lane(x, y, radius=5)
            pts = m.discretize_lanes([lane], 0.5)[lane]
            mask = m.get_map_mask((x, y, 50, 50), 0, ["drivable_area", "lane", "ped_crossing", "walkway",
                                                     "stop_line", "lane_divider", "road_divider"], (500, 500))
            rec = m.get_records_in_patch((x - 40, y - 40, x + 40, y + 40), m.non_geometric_layers)
            BitMap(root, loc, "basemap")
            BitMap(root, loc, "semantic_prior")
            out["maps"][loc] = {
                "on_point": m.layers_on_point(x, y), "lane_pts": len(pts),
                "lane_start_gap": float(np.hypot(pts[0][0] - x, pts[0][1] - y)),
                "mask_fill": mask.reshape(mask.shape[0], -1).mean(1).tolist(),
                "records": {k: len(v) for k, v in rec.items()},
                "outgoing": len(m.get_outgoing_lane_ids(lane)),
                "on_drivable": bool(nusc.get("map", log["map_token"])["mask"].is_on_mask(x, y))}
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_devkit")
    synthesize(out, SynthConfig(scenes=2, seed=1, formats=("nuscenes",), render=False))
    return out / "nuscenes"


def test_devkit_reads_tables_maps_and_can_bus(devkit_python, dataroot):
    proc = subprocess.run([str(devkit_python), "-c", SCRIPT, str(dataroot)], capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(res["scenes"]) == 2
    for sc in res["scenes"]:
        assert sc["samples"] == 40 and sc["annotations"] > 40
        assert "vehicle.car" in sc["categories"]
        assert abs(sc["K"][0][0] - 1266.417203046554) < 1e-6
        assert sc["n_vm"] == 40 and abs(sc["n_pose"] - 1000) <= 1 and abs(sc["n_steer"] - 2000) <= 1
        assert sc["route_gap_m"] < 1.0
    assert len(res["maps"]) == 2
    for loc, m in res["maps"].items():
        assert m["on_point"]["drivable_area"] and m["on_point"]["lane"], loc
        assert m["lane_pts"] > 10 and m["outgoing"] >= 1
        fill = m["mask_fill"]
        assert fill[0] > fill[1] > 0 and fill[2] + fill[3] > 0    # drivable > lane > 0; crossings or walkways
        assert m["records"]["lane"] >= 1 and m["records"]["stop_line"] >= 1
        assert m["on_drivable"]
