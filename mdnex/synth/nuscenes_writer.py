"""Write generated scenes as a nuScenes dataroot (version ``v1.0-synth``).

Layout (as the devkit reads it): ``v1.0-synth/<table>.json`` (13 tables), CAM_FRONT JPEGs under
``samples/`` (keyframes) and ``sweeps/`` (12 Hz non-keyframes), empty LIDAR_TOP keyframe
placeholders, ``maps/expansion/<location>.json``, ``maps/<hash>.png`` semantic priors,
``maps/basemap/<location>.png`` and ``can_bus/scene-XXXX_<message>.json``.
Samples are 2 Hz keyframes; each sample_data row has its own ego_pose; sweeps point to the
next sample in time; tokens are deterministic hashes of (seed, table, key).
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import cv2
import numpy as np

from mdnex.paths import SCENARIO_TAGS_FILE
from mdnex.synth import can_bus
from mdnex.synth.camera import Camera, Renderer, optical_to_body, static_scene
from mdnex.synth.fileio import ensure_dir, write_atomic, write_json
from mdnex.synth.nuscenes_map import SEMANTIC_PRIOR_HASH, basemap_png, map_expansion_bytes, semantic_prior_png, token
from mdnex.synth.scene import GeneratedScene, description, explanation_records, scenario_records, town_for
from mdnex.synth.snapshot import ego_pose, render_frame, snapshot

VERSION = "v1.0-synth"
CAM_HZ = 12
KEY_EVERY = 6                 # 12 Hz camera / 2 Hz keyframes
LIDAR_AFTER_CAM_US = 12_000   # the sample (lidar) time trails the camera keyframe slightly
ANNOTATION_RANGE_M = 55.0
JPEG_QUALITY = 80
CAM_K = np.array([[1266.417203046554, 0.0, 816.2670197447984], [0.0, 1266.417203046554, 491.50706579294757],
                  [0.0, 0.0, 1.0]])
CAM_T = np.array([1.70079118954, 0.0159456324149, 1.51095763913])
LIDAR_T = np.array([0.943713, 0.0, 1.84023])
WIDTH, HEIGHT = 1600, 900
CATEGORIES = [
    ("animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.construction_worker", "Construction worker"),
    ("human.pedestrian.personal_mobility", "A small electric or self-propelled vehicle."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles in a row."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, SUVs."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly."),
    ("vehicle.trailer", "Any vehicle trailer, both for trucks, cars and bikes."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks."),
]
ATTRIBUTES = [
    ("vehicle.moving", "Vehicle is moving."), ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is "
                                                "currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."), ("pedestrian.moving", "The human is moving."),
]
VISIBILITY = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%")]
KIND_CATEGORY = {"car": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid",
                 "bicycle": "vehicle.bicycle", "pedestrian": "human.pedestrian.adult"}
CAN_BLACKLIST = set(range(161, 169)) | set(range(170, 177)) | set(range(309, 315)) | {419}
ROUTE_BLACKLIST = {71, 73, 74, 75, 76, 85, 100, 101, 106, 107, 108, 109, 110, 112, 113, 114, 115, 116, 117, 118,
                   119, 261, 262, 263, 264, 276, 302, 303, 304, 305, 306, 334, 388, 389, 390, 436, 499, 500, 501,
                   502, 504, 505, 506, 507, 508, 509, 510, 511, 512, 513, 514, 515, 517, 518, 547, 548, 549, 550,
                   551, 556, 557, 558, 559, 560, 561, 562, 563, 564, 565, 730, 731, 733, 734, 735, 736, 737, 738,
                   778, 780, 781, 782, 783, 784, 904, 905, 1073, 1074}


def scene_numbers(n: int) -> list[int]:
    """Scene numbers 1, 2, ... skipping those the devkit's CAN-bus API treats as special."""
    out, k = [], 1
    while len(out) < n:
        if k not in CAN_BLACKLIST and k not in ROUTE_BLACKLIST:
            out.append(k)
        k += 1
    if out and out[-1] > 9999:
        raise ValueError("too many scenes for scene-XXXX names")
    return out


def camera() -> Camera:
    return Camera(K=CAM_K, R=optical_to_body(), t=CAM_T, width=WIDTH, height=HEIGHT)


def _quat_yaw(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _rot_to_quat(R: np.ndarray) -> list[float]:
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return [float(w), float(x), float(y), float(z)]


_RENDERERS: dict = {}


def cached_renderer(town, seed: int, cam: Camera, time_of_day: str, weather: str) -> Renderer:
    """One renderer per (town, camera size, conditions) and process; the static scene is shared."""
    skey = ("static", town.location, town.seed, seed)
    if skey not in _RENDERERS:
        _RENDERERS[skey] = static_scene(town, seed)
    key = (town.location, town.seed, seed, cam.width, cam.height, time_of_day, weather)
    if key not in _RENDERERS:
        _RENDERERS[key] = Renderer(_RENDERERS[skey], cam, time_of_day, weather)
    return _RENDERERS[key]


class NuScenesWriter:
    """Streams scenes into a dataroot; :meth:`close` writes the tables and maps."""

    annotation_range_m = ANNOTATION_RANGE_M
    """Agents within this distance of the ego are annotated (``mdnex.synth.scale`` widens it)."""

    def __init__(self, root: Path, seed: int, render: bool = True):
        self.root = Path(root)
        self.seed, self.render = seed, render
        self.t = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log",
                                  "map", "sample_annotation", "instance", "category", "attribute", "visibility")}
        self.towns = {}
        self.explanations = []
        self.scenario_tags = []
        self.bytes = {"camera": 0, "tables": 0, "can_bus": 0, "maps": 0}
        for sub in ("", "samples/CAM_FRONT", "sweeps/CAM_FRONT", "samples/LIDAR_TOP", "maps/expansion",
                    "maps/basemap", "can_bus", VERSION):
            ensure_dir(self.root / sub)
        self.cat_tok = {name: self.tok("category", name) for name, _ in CATEGORIES}
        self.attr_tok = {name: self.tok("attribute", name) for name, _ in ATTRIBUTES}
        self.sensor_tok = {"CAM_FRONT": self.tok("sensor", "CAM_FRONT"), "LIDAR_TOP": self.tok("sensor", "LIDAR_TOP")}

    def tok(self, *parts) -> str:
        return token("nuscenes", self.seed, *parts)

    def add_scene(self, g: GeneratedScene, number: int) -> None:
        spec, sim = g.spec, g.sim
        town = sim.town
        self.towns[town.location] = town
        name = f"scene-{number:04d}"
        tz = "+0800" if town.location.startswith("singapore") else "-0400"
        veh = "n015" if town.location.startswith("singapore") else "n008"
        when = dt.datetime.fromtimestamp(spec.t0_us / 1e6, dt.UTC)
        logfile = f"{veh}-{when:%Y-%m-%d-%H-%M-%S}{tz}"
        log_tok = self.tok("log", name)
        self.t["log"].append({"token": log_tok, "logfile": logfile, "vehicle": veh,
                              "date_captured": f"{when:%Y-%m-%d}", "location": town.location})
        cs_cam = self.tok("calibrated_sensor", name, "CAM_FRONT")
        cs_lid = self.tok("calibrated_sensor", name, "LIDAR_TOP")
        self.t["calibrated_sensor"] += [
            {"token": cs_cam, "sensor_token": self.sensor_tok["CAM_FRONT"], "translation": CAM_T.tolist(),
             "rotation": _rot_to_quat(optical_to_body()), "camera_intrinsic": CAM_K.tolist()},
            {"token": cs_lid, "sensor_token": self.sensor_tok["LIDAR_TOP"], "translation": LIDAR_T.tolist(),
             "rotation": _quat_yaw(-np.pi / 2), "camera_intrinsic": []}]
        n_cam = int(round(spec.duration_s * CAM_HZ))
        cam_t = np.arange(n_cam) / CAM_HZ                      # scene time [s]
        key_idx = np.arange(0, n_cam, KEY_EVERY)
        sample_us = [spec.t0_us + int(round(cam_t[j] * 1e6)) + LIDAR_AFTER_CAM_US for j in key_idx]
        sample_tok = [self.tok("sample", name, k) for k in range(len(key_idx))]
        scene_tok = self.tok("scene", name)
        for k, st in enumerate(sample_tok):
            self.t["sample"].append({"token": st, "timestamp": sample_us[k], "scene_token": scene_tok,
                                     "prev": sample_tok[k - 1] if k > 0 else "",
                                     "next": sample_tok[k + 1] if k + 1 < len(sample_tok) else ""})
        self.t["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(sample_tok),
                                "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                                "name": name, "description": description(g)})
        # --- camera sample_data (12 Hz) and lidar keyframes (2 Hz)
        renderer = self._renderer(town, spec)
        cam_rows = []
        for j, tj in enumerate(cam_t):
            ts = spec.t0_us + int(round(tj * 1e6))
            key = j % KEY_EVERY == 0
            k_next = int(np.searchsorted(np.array(sample_us), ts))
            fname = f"{'samples' if key else 'sweeps'}/CAM_FRONT/{logfile}__CAM_FRONT__{ts}.jpg"
            sd = self.tok("sample_data", name, "CAM_FRONT", j)
            self._ego_pose(sd, sim, tj, ts)
            cam_rows.append({"token": sd, "sample_token": sample_tok[min(k_next, len(sample_tok) - 1)],
                             "ego_pose_token": sd, "calibrated_sensor_token": cs_cam, "filename": fname,
                             "fileformat": "jpg", "width": WIDTH, "height": HEIGHT, "timestamp": ts,
                             "is_key_frame": bool(key), "next": "", "prev": ""})
            if self.render:
                img = render_frame(renderer, sim, float(tj))
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                self.bytes["camera"] += write_atomic(self.root / fname, buf.tobytes())
        lid_rows = []
        for k in range(len(key_idx)):
            ts = sample_us[k]
            sd = self.tok("sample_data", name, "LIDAR_TOP", k)
            fname = f"samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin"
            self._ego_pose(sd, sim, (ts - spec.t0_us) / 1e6, ts)
            lid_rows.append({"token": sd, "sample_token": sample_tok[k], "ego_pose_token": sd,
                             "calibrated_sensor_token": cs_lid, "filename": fname, "fileformat": "pcd",
                             "width": 0, "height": 0, "timestamp": ts, "is_key_frame": True, "next": "", "prev": ""})
            # placeholder: a valid, empty float32 x 5 point cloud
            write_atomic(self.root / fname, b"")
        for rows in (cam_rows, lid_rows):
            for i, r in enumerate(rows):
                r["prev"] = rows[i - 1]["token"] if i > 0 else ""
                r["next"] = rows[i + 1]["token"] if i + 1 < len(rows) else ""
            self.t["sample_data"] += rows
        self._annotations(name, sim, sample_tok, sample_us, spec.t0_us)
        # --- CAN bus
        left = np.zeros(len(sim.ego.v), bool)
        right = np.zeros(len(sim.ego.v), bool)
        for e in g.explanations:
            sl = slice(int(round(e.start_s * 10)), int(round(e.end_s * 10)) + 1)
            if e.maneuver.endswith("left"):
                left[sl] = True
            elif e.maneuver.endswith("right"):
                right[sl] = True
        msgs = can_bus.messages(sim.ego, spec.t0_us, spec.duration_s, {"left": left, "right": right})
        for m, lst in msgs.items():
            self.bytes["can_bus"] += write_json(self.root / "can_bus" / f"{name}_{m}.json", lst)
        self.explanations += explanation_records(g, name, spec.t0_us)
        self.scenario_tags += scenario_records(g, name, spec.t0_us)

    def _renderer(self, town, spec) -> Renderer:
        return cached_renderer(town, self.seed, camera(), spec.time_of_day, spec.weather)

    def part(self) -> dict:
        """What :meth:`add_scene` collected (rows, explanations, byte counts), for :meth:`merge`."""
        return {"t": self.t, "explanations": self.explanations, "scenario_tags": self.scenario_tags,
                "bytes": self.bytes, "towns": sorted(self.towns)}

    def merge(self, part: dict) -> None:
        """Append the rows of scenes written by another writer (e.g. in a worker process)."""
        for k, rows in part["t"].items():
            self.t[k] += rows
        self.explanations += part["explanations"]
        self.scenario_tags += part["scenario_tags"]
        for k, v in part["bytes"].items():
            self.bytes[k] += v
        for loc in part["towns"]:
            # towns are deterministic in (location, seed): rebuilt here rather than shipped between processes
            self.towns.setdefault(loc, town_for(loc, self.seed))

    def _ego_pose(self, tok_: str, sim, t_s: float, ts: int) -> None:
        x, y, yaw, _ = ego_pose(sim, t_s)
        self.t["ego_pose"].append({"token": tok_, "timestamp": ts, "rotation": _quat_yaw(float(yaw)),
                                   "translation": [float(x), float(y), 0.0]})

    def _annotations(self, name, sim, sample_tok, sample_us, t0_us) -> None:
        inst: dict = {}
        for k, (st, ts) in enumerate(zip(sample_tok, sample_us)):
            t_s = (ts - t0_us) / 1e6
            snap = snapshot(sim, t_s)
            ex, ey, _, _ = ego_pose(sim, t_s)
            if not len(snap.ids):
                continue
            d = np.hypot(snap.boxes[:, 0] - ex, snap.boxes[:, 1] - ey)
            for i in np.nonzero(d < self.annotation_range_m)[0]:
                aid, kind = int(snap.ids[i]), snap.kinds[i]
                cx, cy, _, yaw, length, width, height = snap.boxes[i]
                rec_tok = self.tok("sample_annotation", name, aid, k)
                if kind == "pedestrian":
                    attr = "pedestrian.moving" if snap.speed[i] > 0.3 else "pedestrian.standing"
                elif kind == "bicycle":
                    attr = "cycle.with_rider"
                elif snap.parked[i]:
                    attr = "vehicle.parked"
                else:
                    attr = "vehicle.moving" if snap.speed[i] > 0.5 else "vehicle.stopped"
                vis = "4" if d[i] < 20 else "3" if d[i] < 32 else "2" if d[i] < 45 else "1"
                n_lidar = int(max(1, round(3000.0 * length * height / max(d[i], 2.0) ** 2)))
                n_radar = int(round(40.0 / max(d[i], 4.0))) if kind in ("car", "truck", "bus") else 0
                chain = inst.setdefault(aid, {"kind": kind, "anns": []})
                chain["anns"].append({
                    "token": rec_tok, "sample_token": st, "instance_token": self.tok("instance", name, aid),
                    "visibility_token": vis, "attribute_tokens": [self.attr_tok[attr]],
                    "translation": [float(cx), float(cy), float(height / 2)],
                    "size": [float(width), float(length), float(height)], "rotation": _quat_yaw(float(yaw)),
                    "prev": "", "next": "", "num_lidar_pts": n_lidar, "num_radar_pts": n_radar})
        for aid, chain in inst.items():
            anns = chain["anns"]
            for i, a in enumerate(anns):
                a["prev"] = anns[i - 1]["token"] if i > 0 else ""
                a["next"] = anns[i + 1]["token"] if i + 1 < len(anns) else ""
            self.t["sample_annotation"] += anns
            self.t["instance"].append({"token": self.tok("instance", name, aid),
                                       "category_token": self.cat_tok[KIND_CATEGORY[chain["kind"]]],
                                       "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                       "last_annotation_token": anns[-1]["token"]})

    def close(self) -> dict:
        """Write tables, maps and explanations; returns byte counts per part."""
        self.t["category"] = [{"token": self.cat_tok[n], "name": n, "description": d} for n, d in CATEGORIES]
        self.t["attribute"] = [{"token": self.attr_tok[n], "name": n, "description": d} for n, d in ATTRIBUTES]
        self.t["visibility"] = [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITY]
        self.t["sensor"] = [{"token": self.sensor_tok["CAM_FRONT"], "channel": "CAM_FRONT", "modality": "camera"},
                            {"token": self.sensor_tok["LIDAR_TOP"], "channel": "LIDAR_TOP", "modality": "lidar"}]
        for loc, town in sorted(self.towns.items()):
            logs = [l["token"] for l in self.t["log"] if l["location"] == loc]
            self.t["map"].append({"token": SEMANTIC_PRIOR_HASH[loc], "log_tokens": logs, "category": "semantic_prior",
                                  "filename": f"maps/{SEMANTIC_PRIOR_HASH[loc]}.png"})
            self.bytes["maps"] += write_atomic(self.root / "maps" / f"{SEMANTIC_PRIOR_HASH[loc]}.png",
                                               semantic_prior_png(town))
            self.bytes["maps"] += write_atomic(self.root / "maps" / "basemap" / f"{loc}.png", basemap_png(town))
            self.bytes["maps"] += write_atomic(self.root / "maps" / "expansion" / f"{loc}.json",
                                               map_expansion_bytes(town))
        for name, rows in self.t.items():
            self.bytes["tables"] += write_json(self.root / VERSION / f"{name}.json", rows, indent=0)
        text = "".join(_jsonl(r) for r in self.explanations)
        write_atomic(self.root / "explanations.jsonl", text.encode())
        write_atomic(self.root / SCENARIO_TAGS_FILE, "".join(_jsonl(r) for r in self.scenario_tags).encode())
        return dict(self.bytes)


def _jsonl(rec: dict) -> str:
    return json.dumps(rec) + "\n"


def write_nuscenes(root: Path, scenes: list[GeneratedScene], seed: int, render: bool = True) -> dict:
    """Write scenes (already generated) as a dataroot; returns byte counts per part."""
    w = NuScenesWriter(root, seed, render)
    for g, num in zip(scenes, scene_numbers(len(scenes))):
        w.add_scene(g, num)
    return w.close()


__all__ = ["NuScenesWriter", "write_nuscenes", "scene_numbers", "camera", "VERSION"]
