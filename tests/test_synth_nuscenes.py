"""The synthetic nuScenes dataroot: tables, token chains, images, CAN bus, map expansion, explanations."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mdnex.synth.can_bus import STEERING_RATIO
from mdnex.synth.explain import MANEUVERS
from mdnex.synth.run import SynthConfig, synthesize

TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log", "map",
          "sample_annotation", "instance", "category", "attribute", "visibility")


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    synthesize(out, SynthConfig(scenes=1, seed=4, formats=("nuscenes",)))
    return out / "nuscenes"


def _load(root: Path) -> dict:
    return {t: json.loads((root / "v1.0-synth" / f"{t}.json").read_text()) for t in TABLES}


def _chain(rows: list[dict], first: str) -> list[dict]:
    by = {r["token"]: r for r in rows}
    out, tok = [], first
    while tok:
        out.append(by[tok])
        tok = by[tok]["next"]
    return out


def test_tables_and_token_structure(root):
    t = _load(root)
    assert all(t[name] for name in TABLES)
    by = {name: {r["token"]: r for r in rows} for name, rows in t.items()}
    scene = t["scene"][0]
    samples = _chain(t["sample"], scene["first_sample_token"])
    assert len(samples) == scene["nbr_samples"] == 40 and samples[-1]["token"] == scene["last_sample_token"]
    ts = np.array([s["timestamp"] for s in samples])
    assert np.allclose(np.diff(ts), 500_000, atol=2)            # 2 Hz keyframes
    for s in samples[1:]:
        assert by["sample"][s["prev"]]["next"] == s["token"]
    cam = [r for r in t["sample_data"] if r["filename"].split("/")[1] == "CAM_FRONT"]
    first = next(r for r in cam if r["prev"] == "")
    chain = _chain(cam, first["token"])
    assert len(chain) == len(cam) == 240
    cts = np.array([r["timestamp"] for r in chain])
    assert abs(1e6 / np.diff(cts).mean() - 12.0) < 0.05          # ~12 Hz sweeps
    keys = [r for r in chain if r["is_key_frame"]]
    assert len(keys) == 40 and all(r["filename"].startswith("samples/") for r in keys)
    sample_ts = {s["token"]: s["timestamp"] for s in samples}
    for r in chain:
        # keyframes sit next to their sample; a sweep points to the next sample in time
        st = sample_ts[r["sample_token"]]
        if r["is_key_frame"]:
            assert abs(st - r["timestamp"]) < 20_000
        elif r["timestamp"] < ts[-1]:
            assert st >= r["timestamp"] and st - r["timestamp"] <= 500_000
        pose = by["ego_pose"][r["ego_pose_token"]]
        assert pose["timestamp"] == r["timestamp"] and pose["translation"][2] == 0.0
        assert by["sensor"][by["calibrated_sensor"][r["calibrated_sensor_token"]]["sensor_token"]]["channel"] == \
            "CAM_FRONT"
        assert (root / r["filename"]).is_file()
    lidar = [r for r in t["sample_data"] if "LIDAR_TOP" in r["filename"]]
    assert len(lidar) == 40 and all((root / r["filename"]).stat().st_size == 0 for r in lidar)
    for inst in t["instance"]:
        anns = _chain(t["sample_annotation"], inst["first_annotation_token"])
        assert len(anns) == inst["nbr_annotations"] and anns[-1]["token"] == inst["last_annotation_token"]
        assert by["category"][inst["category_token"]]["name"].split(".")[0] in ("vehicle", "human")
    ann = t["sample_annotation"][0]
    w, l, h = ann["size"]
    assert l > w and abs(ann["translation"][2] - h / 2) < 1e-6
    assert t["log"][0]["location"] in ("singapore-onenorth", "boston-seaport", "singapore-hollandvillage",
                                       "singapore-queenstown")
    assert t["map"][0]["log_tokens"] == [t["log"][0]["token"]]
    assert (root / t["map"][0]["filename"]).is_file()


def test_camera_images_are_rendered_frames(root):
    t = _load(root)
    cam = sorted((r for r in t["sample_data"] if "CAM_FRONT" in r["filename"]), key=lambda r: r["timestamp"])
    a = cv2.imread(str(root / cam[0]["filename"]))
    b = cv2.imread(str(root / cam[-1]["filename"]))
    assert a.shape == (900, 1600, 3)
    name = Path(cam[0]["filename"]).name
    log = t["log"][0]["logfile"]
    assert name == f"{log}__CAM_FRONT__{cam[0]['timestamp']}.jpg"
    raw = (root / cam[0]["filename"]).read_bytes()
    assert raw[:2] == b"\xff\xd8" and b"JFIF" in raw[:20]
    # sky above, ground below, and the scene changes over 20 s
    assert a[:200].mean(axis=(0, 1))[0] > a[700:].mean(axis=(0, 1))[0]
    assert len(np.unique(a.reshape(-1, 3) // 16, axis=0)) > 8
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 3


def test_can_bus_rates_units_and_signs(root):
    scene = json.loads((root / "v1.0-synth" / "scene.json").read_text())[0]["name"]
    can = {m: json.loads((root / "can_bus" / f"{scene}_{m}.json").read_text())
           for m in ("pose", "vehicle_monitor", "steeranglefeedback", "meta", "route")}
    def rate(msgs):
        return (len(msgs) - 1) / ((msgs[-1]["utime"] - msgs[0]["utime"]) / 1e6)
    assert abs(rate(can["pose"]) - 50) < 0.5
    assert abs(rate(can["steeranglefeedback"]) - 100) < 1
    assert abs(rate(can["vehicle_monitor"]) - 2) < 0.05
    sf_t = np.array([m["utime"] for m in can["steeranglefeedback"]])
    sf_v = np.array([m["value"] for m in can["steeranglefeedback"]])
    for vm in can["vehicle_monitor"]:
        i = int(np.argmin(np.abs(sf_t - vm["utime"])))
        assert abs(vm["steering"] - np.degrees(sf_v[i])) < 1.0
    # pose: global position equals ego_pose; speed in the ego frame matches vehicle_monitor (km/h)
    poses = json.loads((root / "v1.0-synth" / "ego_pose.json").read_text())
    ep = min(poses, key=lambda p: abs(p["timestamp"] - can["pose"][100]["utime"]))
    assert np.hypot(*(np.array(ep["translation"][:2]) - can["pose"][100]["pos"][:2])) < 0.6
    pt = np.array([m["utime"] for m in can["pose"]])
    for vm in can["vehicle_monitor"][::5]:
        i = int(np.argmin(np.abs(pt - vm["utime"])))
        assert abs(vm["vehicle_speed"] / 3.6 - can["pose"][i]["vel"][0]) < 0.3
    # left turns steer positive: yaw rate and steering share their sign
    yr = np.array([m["rotation_rate"][2] for m in can["pose"]])
    st = np.interp(pt, sf_t, sf_v) / STEERING_RATIO
    big = np.abs(yr) > 0.05
    if big.any():
        assert (np.sign(yr[big]) == np.sign(st[big])).mean() > 0.95
    meta = can["meta"]
    assert meta["POSE"]["message_count"] == len(can["pose"]) and "vehicle_speed" in meta["VEHICLE_MONITOR"]["var_stats"]
    assert len(can["route"]) > 10 and len(can["route"][0]) == 2


def test_map_expansion_layout(root):
    loc = json.loads((root / "v1.0-synth" / "log.json").read_text())[0]["location"]
    m = json.loads((root / "maps" / "expansion" / f"{loc}.json").read_text())
    for layer in ("node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane", "lane_connector",
                  "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
                  "traffic_light", "arcline_path_3", "connectivity", "canvas_edge", "version"):
        assert layer in m, layer
    assert m["version"] == "1.3" and len(m["canvas_edge"]) == 2
    nodes = {n["token"] for n in m["node"]}
    for p in m["polygon"]:
        assert set(p["exterior_node_tokens"]) <= nodes
    lanes = {l["token"] for l in m["lane"]} | {l["token"] for l in m["lane_connector"]}
    assert set(m["arcline_path_3"]) == lanes == set(m["connectivity"])
    for _tok, c in m["connectivity"].items():
        assert set(c["incoming"]) | set(c["outgoing"]) <= lanes
    tl = {t["token"] for t in m["traffic_light"]}
    assert all(set(s["traffic_light_tokens"]) <= tl for s in m["stop_line"])
    assert {s["stop_line_type"] for s in m["stop_line"]} <= {"TRAFFIC_LIGHT", "PED_CROSSING", "STOP_SIGN"}
    assert all(s["traffic_light_tokens"] for s in m["stop_line"] if s["stop_line_type"] == "TRAFFIC_LIGHT")


def test_explanations_jsonl(root):
    lines = (root / "explanations.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    scene = json.loads((root / "v1.0-synth" / "scene.json").read_text())[0]["name"]
    assert recs and {r["source_id"] for r in recs} == {scene}
    for r in recs:
        assert set(r) == {"source_id", "start_us", "end_us", "maneuver", "action", "justification"}
        assert r["maneuver"] in MANEUVERS and r["end_us"] > r["start_us"]
        assert r["justification"].startswith(("because", "to "))
