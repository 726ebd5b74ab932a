"""A minimal raw nuScenes dataroot: one junction of two roads, two short scenes.

Written in the genuine on-disk layout (``v1.0-<version>/*.json`` tables with token chains,
``maps/expansion/<location>.json`` v1.3, ``can_bus/scene-XXXX_*.json``, CAM_FRONT JPEGs
under ``samples/`` and ``sweeps/``, ``explanations.jsonl``) so the converter and the
nuscenes-devkit can both read it. The procedural benchmark world is ``mdnex synth``; this is
the small, fast dataroot for examples and tests.

* ``scene-0001``: eastbound, left turn at the junction at 6 m/s for 12 s, with CAN (pose
  ends 0.3 s early), a lead car, a walking pedestrian and a cone.
* ``scene-0002``: westbound straight at 5 m/s for 8 s, no CAN files, one CAM_FRONT file missing.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np

LOCATION = "singapore-onenorth"
LANE_W = 3.5
Y_EW, X_NS = 1200.0, 500.0          # road centre lines [m]
ROAD = (300.0, 700.0, 1000.0, 1400.0)  # EW road x span, NS road y span
STEERING_RATIO = 15.0
WHEELBASE_M = 2.588
CAM_W, CAM_H = 160, 90


def _tok(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


class _MapWriter:
    def __init__(self):
        self.js = {k: [] for k in ("node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane",
                                   "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider",
                                   "lane_divider", "traffic_light", "lane_connector")}
        self.js.update(version="1.3", canvas_edge=[1585.6, 2025.0], arcline_path_3={}, connectivity={})

    def _nodes(self, pts) -> list[str]:
        out = []
        for x, y in pts:
            t = _tok("node", len(self.js["node"]))
            self.js["node"].append({"token": t, "x": float(x), "y": float(y)})
            out.append(t)
        return out

    def polygon(self, ext, holes=()) -> str:
        t = _tok("polygon", len(self.js["polygon"]))
        self.js["polygon"].append({"token": t, "exterior_node_tokens": self._nodes(ext),
                                   "holes": [{"node_tokens": self._nodes(h)} for h in holes]})
        return t

    def line(self, pts) -> str:
        t = _tok("line", len(self.js["line"]))
        self.js["line"].append({"token": t, "node_tokens": self._nodes(pts)})
        return t

    def add(self, layer, **rec) -> str:
        rec["token"] = _tok(layer, len(self.js[layer]))
        self.js[layer].append(rec)
        return rec["token"]


def _rect(x0, y0, x1, y1):
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def build_map() -> dict:
    """The map expansion JSON object of the minimal location."""
    m = _MapWriter()
    x0, x1, y0, y1 = ROAD
    h = LANE_W
    cross = [(x0, Y_EW - h), (X_NS - h, Y_EW - h), (X_NS - h, y0), (X_NS + h, y0), (X_NS + h, Y_EW - h),
             (x1, Y_EW - h), (x1, Y_EW + h), (X_NS + h, Y_EW + h), (X_NS + h, y1), (X_NS - h, y1),
             (X_NS - h, Y_EW + h), (x0, Y_EW + h)]
    m.add("drivable_area", polygon_tokens=[m.polygon(cross)])
    # a car park with an island (a polygon with a hole)
    m.add("drivable_area", polygon_tokens=[m.polygon(_rect(560, 1212, 620, 1250), [_rect(575, 1222, 605, 1240)])])
    m.add("carpark_area", polygon_token=m.polygon(_rect(560, 1212, 620, 1250)), orientation=0.0, road_block_token="")
    jx0, jx1, jy0, jy1 = X_NS - h, X_NS + h, Y_EW - h, Y_EW + h
    lanes = {  # name: (polygon rect, start pose, end pose)
        "eb_w": (_rect(x0, Y_EW - h, jx0, Y_EW), (x0, Y_EW - h / 2, 0.0), (jx0, Y_EW - h / 2, 0.0)),
        "eb_e": (_rect(jx1, Y_EW - h, x1, Y_EW), (jx1, Y_EW - h / 2, 0.0), (x1, Y_EW - h / 2, 0.0)),
        "wb_e": (_rect(jx1, Y_EW, x1, Y_EW + h), (x1, Y_EW + h / 2, math.pi), (jx1, Y_EW + h / 2, math.pi)),
        "wb_w": (_rect(x0, Y_EW, jx0, Y_EW + h), (jx0, Y_EW + h / 2, math.pi), (x0, Y_EW + h / 2, math.pi)),
        "nb_s": (_rect(X_NS, y0, X_NS + h, jy0), (X_NS + h / 2, y0, math.pi / 2), (X_NS + h / 2, jy0, math.pi / 2)),
        "nb_n": (_rect(X_NS, jy1, X_NS + h, y1), (X_NS + h / 2, jy1, math.pi / 2), (X_NS + h / 2, y1, math.pi / 2)),
        "sb_n": (_rect(X_NS - h, jy1, X_NS, y1), (X_NS - h / 2, y1, -math.pi / 2), (X_NS - h / 2, jy1, -math.pi / 2)),
        "sb_s": (_rect(X_NS - h, y0, X_NS, jy0), (X_NS - h / 2, jy0, -math.pi / 2), (X_NS - h / 2, y0, -math.pi / 2)),
    }
    tokens = {}
    for name, (rect, a, b) in lanes.items():
        t = m.add("lane", polygon_token=m.polygon(rect), lane_type="CAR", from_edge_line_token="",
                  to_edge_line_token="", left_lane_divider_segments=[], right_lane_divider_segments=[])
        tokens[name] = t
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        m.js["arcline_path_3"][t] = [{"start_pose": list(a), "end_pose": list(b), "shape": "LSL",
                                      "radius": 999.0, "segment_length": [0.0, length, 0.0]}]
    r = h / 2 + h  # left turn radius from the eastbound lane onto the northbound lane: 5.25 m
    conns = {"eb_w>nb_n": ((jx0, Y_EW - h / 2, 0.0), (X_NS + h / 2, jy1, math.pi / 2), "LSL", r,
                           [math.pi / 2 * r, 0.0, 0.0]),
             "eb_w>eb_e": ((jx0, Y_EW - h / 2, 0.0), (jx1, Y_EW - h / 2, 0.0), "LSL", 999.0, [0.0, 2 * h, 0.0])}
    for name, (a, b, shape, radius, seg) in conns.items():
        src, dst = name.split(">")
        t = m.add("lane_connector", polygon_token=m.polygon(_rect(jx0, jy0, jx1, jy1)))
        m.js["arcline_path_3"][t] = [{"start_pose": list(a), "end_pose": list(b), "shape": shape,
                                      "radius": radius, "segment_length": seg}]
        m.js["connectivity"][t] = {"incoming": [tokens[src]], "outgoing": [tokens[dst]]}
        m.js["connectivity"].setdefault(tokens[src], {"incoming": [], "outgoing": []})["outgoing"].append(t)
    for side in (-1, 1):  # walkways along the EW road, split at the junction
        ya, yb = sorted((Y_EW + side * h, Y_EW + side * (h + 3.0)))
        m.add("walkway", polygon_token=m.polygon(_rect(x0, ya, jx0 - 0.5, yb)))
        m.add("walkway", polygon_token=m.polygon(_rect(jx1 + 0.5, ya, x1, yb)))
    xings = {"w": _rect(jx0 - 4.0, jy0, jx0 - 1.0, jy1), "e": _rect(jx1 + 1.0, jy0, jx1 + 4.0, jy1),
             "s": _rect(jx0, jy0 - 4.0, jx1, jy0 - 1.0), "n": _rect(jx0, jy1 + 1.0, jx1, jy1 + 4.0)}
    xt = {k: m.add("ped_crossing", polygon_token=m.polygon(v), road_segment_token="") for k, v in xings.items()}
    # stop lines are stop *areas* in the expansion (a few metres deep), as in the real maps
    tl = m.add("traffic_light", line_token=m.line([(jx0 - 8.0, jy0 - 1.0), (jx0 - 8.0, jy0 - 0.5)]),
               traffic_light_type="VERTICAL", from_road_block_token="", items=[], pose={})
    m.add("stop_line", polygon_token=m.polygon(_rect(jx0 - 7.5, jy0, jx0 - 4.5, Y_EW)), stop_line_type="TRAFFIC_LIGHT",
          ped_crossing_tokens=[], traffic_light_tokens=[tl], road_block_token="")
    m.add("stop_line", polygon_token=m.polygon(_rect(jx1 + 4.5, Y_EW, jx1 + 7.5, jy1)), stop_line_type="PED_CROSSING",
          ped_crossing_tokens=[xt["e"]], traffic_light_tokens=[], road_block_token="")
    m.add("lane_divider", line_token=m.line([(x0, Y_EW), (jx0 - 4.0, Y_EW)]), lane_divider_segments=[])
    m.add("lane_divider", line_token=m.line([(X_NS, y0), (X_NS, jy0 - 4.0)]), lane_divider_segments=[])
    # a divider that wiggles out of and back into a crop (a MultiLineString after clipping)
    zig = [(jx1 + 4.0 + 4.0 * k, Y_EW + (0.0 if k % 2 == 0 else 9.0)) for k in range(12)]
    m.add("road_divider", line_token=m.line([(jx1 + 4.0, Y_EW), (x1, Y_EW)]), road_segment_token="")
    m.add("road_divider", line_token=m.line(zig), road_segment_token="")
    m.add("road_divider", line_token=m.line([(X_NS, jy1 + 4.0), (X_NS, y1)]), road_segment_token="")
    return m.js


def _path(kind: str, s: np.ndarray):
    """Ego rear-axle path (x, y, yaw) at arc lengths s [m]."""
    h = LANE_W
    if kind == "left_turn":
        x_start, r = X_NS - h - 51.5, h / 2 + h
        straight = 51.5
        arc = math.pi / 2 * r
        x = np.where(s <= straight, x_start + s, X_NS - h + r * np.sin(np.clip((s - straight) / r, 0, math.pi / 2)))
        y = np.where(s <= straight, Y_EW - h / 2,
                     Y_EW - h / 2 + r * (1 - np.cos(np.clip((s - straight) / r, 0, math.pi / 2))))
        yaw = np.clip((s - straight) / r, 0, math.pi / 2)
        after = s > straight + arc
        x = np.where(after, X_NS + h / 2, x)
        y = np.where(after, Y_EW + h + (s - straight - arc), y)
        return x, y, yaw
    x = 650.0 - s
    return x, np.full_like(s, Y_EW + h / 2), np.full_like(s, math.pi)


def _quat(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _jpeg(k: int) -> bytes:
    img = np.zeros((CAM_H, CAM_W, 3), np.uint8)
    img[: CAM_H // 2] = (200, 160, 120)
    img[CAM_H // 2:] = (90, 90, 90)
    cv2.putText(img, str(k), (10, 70), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return buf.tobytes()


def write_dataroot(root: str | Path, version: str = "v1.0-mini", n_scenes: int = 2,
                   duration_s: float | None = None, names: list[str] | None = None,
                   start_us: int = 1_700_000_000_000_000) -> Path:
    """Write the minimal dataroot under ``root``; returns its path.

    Scenes alternate the left-turn (with CAN) and westbound (no CAN) drives; ``duration_s``
    overrides their lengths (12 s and 8 s); ``names`` their names (``scene-0001``, ...);
    scene k starts at ``start_us + k * 100 s``.
    """
    root = Path(root)
    (root / version).mkdir(parents=True, exist_ok=True)
    (root / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    (root / "can_bus").mkdir(parents=True, exist_ok=True)
    (root / "maps" / "expansion" / f"{LOCATION}.json").write_text(json.dumps(build_map()))
    T = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log", "map",
                         "sample_annotation", "instance", "category", "attribute", "visibility")}
    sensors = {"CAM_FRONT": ("camera", [1.70, 0.016, 1.51], [0.5, -0.5, 0.5, -0.5],
                             [[126.64, 0.0, 81.63], [0.0, 126.64, 49.15], [0.0, 0.0, 1.0]]),
               "LIDAR_TOP": ("lidar", [0.94, 0.0, 1.84], [1.0, 0.0, 0.0, 0.0], [])}
    cs_tok = {}
    for ch, (mod, tr, rot, K) in sensors.items():
        st = _tok("sensor", ch)
        T["sensor"].append({"token": st, "channel": ch, "modality": mod})
        cs_tok[ch] = _tok("cs", ch)
        T["calibrated_sensor"].append({"token": cs_tok[ch], "sensor_token": st, "translation": tr, "rotation": rot,
                                       "camera_intrinsic": K})
    cats = {c: _tok("category", c) for c in ("vehicle.car", "human.pedestrian.adult", "movable_object.trafficcone")}
    T["category"] = [{"token": t, "name": c, "description": c} for c, t in cats.items()]
    T["attribute"] = [{"token": _tok("attr", "moving"), "name": "vehicle.moving", "description": ""}]
    T["visibility"] = [{"token": "4", "level": "v80-100", "description": ""}]
    log_tok = _tok("log", 0)
    T["log"].append({"token": log_tok, "logfile": "n000-2026-01-01-00-00-00+0000", "vehicle": "n000",
                     "date_captured": "2026-01-01", "location": LOCATION})
    T["map"].append({"token": _tok("map"), "log_tokens": [log_tok], "category": "semantic_prior",
                     "filename": "maps/53992ee3023e5494b90c316c183be829.png"})
    expl = []
    specs = []
    for k in range(n_scenes):
        turn = k % 2 == 0
        name = names[k] if names else f"scene-{k + 1:04d}"
        specs.append((name, "left_turn" if turn else "straight", 6.0 if turn else 5.0,
                      duration_s or (12.0 if turn else 8.0), start_us + k * 100_000_000, turn))
    for name, kind, v, dur, t0, with_can in specs:
        _write_scene(root, T, name, kind, v, dur, t0, with_can, log_tok, cs_tok, cats, expl)
    for k, rows in T.items():
        (root / version / f"{k}.json").write_text(json.dumps(rows, indent=0))
    with open(root / "explanations.jsonl", "w") as f:
        for e in expl:
            f.write(json.dumps(e) + "\n")
    return root


def _chain(rows: list[dict]) -> None:
    for i, r in enumerate(rows):
        r["prev"] = rows[i - 1]["token"] if i else ""
        r["next"] = rows[i + 1]["token"] if i + 1 < len(rows) else ""


def _write_scene(root, T, name, kind, v, dur, t0, with_can, log_tok, cs_tok, cats, expl):
    scene_tok = _tok("scene", name)
    n_samp = int(round(dur / 0.5)) + 1
    jitter = np.array([0, 1700, -900, 2300, 400, -1500])
    samp_t = t0 + np.arange(n_samp) * 500_000 + jitter[np.arange(n_samp) % len(jitter)]
    samples = [{"token": _tok(name, "sample", i), "timestamp": int(t), "scene_token": scene_tok}
               for i, t in enumerate(samp_t)]
    _chain(samples)
    T["sample"] += samples
    T["scene"].append({"token": scene_tok, "name": name, "description": f"Synthetic junction, {kind.replace('_', ' ')}",
                       "log_token": log_tok, "nbr_samples": n_samp, "first_sample_token": samples[0]["token"],
                       "last_sample_token": samples[-1]["token"]})
    t_end = int(samp_t[-1])

    def pose_at(t_us):
        s = v * (np.asarray(t_us, dtype=np.float64) - t0) * 1e-6
        return _path(kind, s)

    missing_cam = name == "scene-0002"
    for ch, period in (("LIDAR_TOP", 50_000), ("CAM_FRONT", 83_333)):
        times = np.arange(t0 + 3_000, t_end + 1, period)
        times = np.union1d(times, samp_t + (2_000 if ch == "CAM_FRONT" else 0)).astype(np.int64)
        times = times[times <= t_end + 2_000]
        rows = []
        for k, t in enumerate(times):
            key = bool(np.min(np.abs(samp_t - t)) <= 2_000)
            si = min(int(np.searchsorted(samp_t, t - 2_000)), n_samp - 1)  # sweeps point to the next sample
            x, y, yaw = (float(a) for a in pose_at(t))
            ep = _tok(name, ch, "ego", k)
            T["ego_pose"].append({"token": ep, "translation": [x, y, 0.0], "rotation": _quat(yaw), "timestamp": int(t)})
            folder = "samples" if key else "sweeps"
            if ch == "CAM_FRONT":
                fn = f"{folder}/CAM_FRONT/n000-2026-01-01-00-00-00+0000__CAM_FRONT__{int(t)}.jpg"
                if not (missing_cam and k == 5):
                    p = root / fn
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.write_bytes(_jpeg(k))
                w, h, fmt = CAM_W, CAM_H, "jpg"
            else:
                fn = f"{folder}/LIDAR_TOP/n000-2026-01-01-00-00-00+0000__LIDAR_TOP__{int(t)}.pcd.bin"
                w, h, fmt = 0, 0, "pcd"
            rows.append({"token": _tok(name, ch, k), "sample_token": samples[si]["token"], "ego_pose_token": ep,
                         "calibrated_sensor_token": cs_tok[ch], "filename": fn, "fileformat": fmt, "width": w,
                         "height": h, "timestamp": int(t), "is_key_frame": key})
        _chain(rows)
        T["sample_data"] += rows
    _write_agents(T, name, kind, v, t0, samples, samp_t, cats)
    if with_can:
        _write_can(root, name, kind, v, t0, t_end, pose_at)
        expl.append({"source_id": name, "start_us": int(t0), "end_us": int(t0 + 3_000_000), "maneuver": "cruise",
                     "action": "the car drives along the road", "justification": "because the lane ahead is clear"})
        expl.append({"source_id": name, "start_us": int(t0 + 8_000_000), "end_us": int(t0 + 10_500_000),
                     "maneuver": "turn_left", "action": "the car turns left",
                     "justification": "because the route continues north"})


def _write_agents(T, name, kind, v, t0, samples, samp_t, cats):
    agents = [("car", "vehicle.car", [1.9, 4.6, 1.6], range(len(samples))),
              ("ped", "human.pedestrian.adult", [0.6, 0.7, 1.75], range(3, min(13, len(samples)))),
              ("cone", "movable_object.trafficcone", [0.4, 0.4, 0.8], range(0, len(samples)))]
    for aname, cat, size, idx in agents:
        inst = _tok(name, "instance", aname)
        anns = []
        for i in idx:
            tt = (samp_t[i] - t0) * 1e-6
            if aname == "car":
                x, y, yaw = (float(a[0]) for a in _path(kind, np.array([v * tt + 15.0])))
                x, y = x + 1.35 * math.cos(yaw), y + 1.35 * math.sin(yaw)  # box centre ahead of the rear axle
            elif aname == "ped":
                x, y, yaw = 460.0 + 1.2 * tt, Y_EW - LANE_W - 1.5, 0.0
            else:
                on_left_turn = kind == "left_turn"
                x, y, yaw = (470.0, Y_EW - LANE_W - 0.5, 0.3) if on_left_turn else (620.0, Y_EW + LANE_W + 0.5, 0.3)
            anns.append({"token": _tok(name, aname, i), "sample_token": samples[i]["token"], "instance_token": inst,
                         "attribute_tokens": [], "visibility_token": "4", "translation": [x, y, size[2] / 2],
                         "size": size, "rotation": _quat(yaw), "num_lidar_pts": 10, "num_radar_pts": 0})
        _chain(anns)
        T["sample_annotation"] += anns
        T["instance"].append({"token": inst, "category_token": cats[cat], "nbr_annotations": len(anns),
                              "first_annotation_token": anns[0]["token"], "last_annotation_token": anns[-1]["token"]})


def _write_can(root, name, kind, v, t0, t_end, pose_at):
    def steer_at(t_us):  # front-wheel angle of the path's curvature
        x, y, yaw = pose_at(np.array([t_us - 50_000, t_us + 50_000]))
        dyaw = float(yaw[1] - yaw[0])
        k = dyaw / max(v * 0.1, 1e-6)
        return math.atan(k * WHEELBASE_M)

    pose = []
    for t in np.arange(t0 + 15_000, t_end - 300_000, 20_000):
        x, y, yaw = (float(a) for a in pose_at(t))
        pose.append({"utime": int(t), "pos": [x, y, 0.0], "orientation": _quat(yaw), "vel": [v, 0.0, 0.0],
                     "accel": [0.0, 0.0, 9.81], "rotation_rate": [0.0, 0.0, 0.0]})
    sf = [{"utime": int(t), "value": steer_at(t) * STEERING_RATIO}
          for t in np.arange(t0 + 8_000, t_end - 100_000, 10_000)]
    vm = []
    for _k, t in enumerate(np.arange(t0 + 470_000, t_end, 500_000)):
        st = steer_at(t) * STEERING_RATIO
        vm.append({"available_distance": 120, "battery_level": 91, "brake": 0, "brake_switch": 1,
                   "gear_position": 7, "left_signal": int(kind == "left_turn" and 6e6 < t - t0 < 10e6),
                   "rear_left_rpm": 200.0, "rear_right_rpm": 200.0, "right_signal": 0,
                   "steering": round(math.degrees(st), 1), "steering_speed": 0.0, "throttle": 48,
                   "utime": int(t), "vehicle_speed": round(v * 3.6, 2), "yaw_rate": 0.0})
    for msg, rows in (("pose", pose), ("steeranglefeedback", sf), ("vehicle_monitor", vm)):
        (root / "can_bus" / f"{name}_{msg}.json").write_text(json.dumps(rows))
