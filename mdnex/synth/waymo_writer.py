"""Write generated scenes as Waymo files: WOMD Scenario TFRecords and perception Frame TFRecords.

* ``scenario/training.tfrecord-XXXXX-of-YYYYY``: Scenario protos, 91 steps at 10 Hz (9.1 s),
  ``current_time_index`` 10, every agent a track (box centre, size, heading, velocity, valid),
  the SDC's ``sdc_track_index``, map features near the scenario, per-step signal states.
* ``perception/segment-<context>_with_camera_labels.tfrecord``: one Frame per 10 Hz step of a
  20 s segment with the FRONT camera JPEG (1920 x 1280) and its calibration, vehicle pose,
  3-D laser labels in the vehicle frame, context stats and map features on the first frame.

Map frame = town frame + :data:`MAP_OFFSET_M`. The vehicle frame has its origin at the rear axle
on the ground, x forward, y left, z up; the Waymo camera frame is x forward (optical axis),
y left, z up, so the FRONT extrinsic is a pure translation.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from mdnex.constants import DT_S
from mdnex.geometry.se2 import wrap_angle
from mdnex.io import waymo_protos as wp
from mdnex.io.tfrecord import TFRecordWriter
from mdnex.paths import SCENARIO_TAGS_FILE
from mdnex.synth.camera import Camera, Renderer, optical_to_body
from mdnex.synth.fileio import ensure_dir, write_atomic
from mdnex.synth.nuscenes_writer import cached_renderer
from mdnex.synth.scene import GeneratedScene, explanation_records, scenario_records
from mdnex.synth.snapshot import ego_pose, render_frame, snapshot
from mdnex.synth.waymo_map import lane_state, map_features, signal_lanes

MAP_OFFSET_M = np.array([4000.0, 2500.0])
SDC_SIZE_M = (5.286, 2.332, 2.33)          # length, width, height (WOMD SDC box)
SDC_WHEELBASE_M = 2.99
SDC_REAR_TO_CENTER_M = 1.45
FRONT_K = (2044.51, 2044.51, 949.57, 633.24)
FRONT_T = np.array([1.539, -0.024, 2.115])
FRONT_W, FRONT_H = 1920, 1280
JPEG_QUALITY = 80
SCENARIOS_PER_SHARD = 8
LABEL_RANGE_M = 75.0
MAP_RADIUS_M = 200.0
LOCATION_NAMES = {"singapore-onenorth": "location_sf", "boston-seaport": "location_phx",
                  "singapore-hollandvillage": "location_other", "singapore-queenstown": "location_other"}
TIME_OF_DAY = {"day": "Day", "dusk": "Dawn/Dusk", "night": "Night"}
TRACK_TYPE = {"car": 1, "truck": 1, "bus": 1, "pedestrian": 2, "bicycle": 3}
LABEL_TYPE = {"car": 1, "truck": 1, "bus": 1, "pedestrian": 2, "bicycle": 4}


def front_camera() -> Camera:
    fu, fv, cu, cv = FRONT_K
    return Camera(K=np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]]), R=optical_to_body(), t=FRONT_T,
                  width=FRONT_W, height=FRONT_H)


def _hex_id(*parts) -> str:
    return hashlib.md5("|".join(map(str, parts)).encode()).hexdigest()[:16]


def _transform(x: float, y: float, yaw: float) -> list[float]:
    """Row-major 4x4 vehicle->world of a level pose."""
    c, s = np.cos(yaw), np.sin(yaw)
    return [c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]


def _ego_centre(sim, t_s):
    x, y, yaw, v = ego_pose(sim, t_s)
    return x + np.cos(yaw) * SDC_REAR_TO_CENTER_M, y + np.sin(yaw) * SDC_REAR_TO_CENTER_M, yaw, v


def scenario_proto(g: GeneratedScene, scenario_id: str, n_steps: int = 91, current_index: int = 10):
    """The Scenario proto of a generated scene (its first ``n_steps`` 10 Hz steps)."""
    sim = g.sim
    sc = wp.Scenario(scenario_id=scenario_id, current_time_index=current_index)
    t = np.arange(n_steps) * DT_S
    sc.timestamps_seconds.extend(float(v) for v in t)
    # the SDC first, then every agent that is valid at some step
    ex, ey, eyaw, ev = _ego_centre(sim, t)
    hi_t = sim.ego.hi["t"]
    vx = np.interp(t, hi_t, sim.ego.hi["v"] * np.cos(sim.ego.hi["yaw"]))
    vy = np.interp(t, hi_t, sim.ego.hi["v"] * np.sin(sim.ego.hi["yaw"]))
    tracks = [(0, 1, SDC_SIZE_M, ex, ey, eyaw, vx, vy, np.ones(n_steps, bool))]
    for tr in sim.tracks:
        valid = tr.valid[:n_steps]
        if not valid.any():
            continue
        x, y = tr.x[:n_steps], tr.y[:n_steps]
        tvx = np.gradient(x) / DT_S if n_steps > 1 else np.zeros(n_steps)
        tvy = np.gradient(y) / DT_S if n_steps > 1 else np.zeros(n_steps)
        tracks.append((tr.id, TRACK_TYPE[tr.kind], (tr.length_m, tr.width_m, tr.height_m), x, y, tr.yaw[:n_steps],
                       tvx, tvy, valid))
    for tid, typ, (L, W, H), x, y, yaw, tvx, tvy, valid in tracks:
        track = sc.tracks.add(id=int(tid), object_type=typ)
        for k in range(n_steps):
            st = track.states.add(valid=bool(valid[k]))
            if valid[k]:
                st.center_x = float(x[k] + MAP_OFFSET_M[0])
                st.center_y = float(y[k] + MAP_OFFSET_M[1])
                st.center_z = float(H / 2)
                st.length, st.width, st.height = float(L), float(W), float(H)
                st.heading = float(wrap_angle(yaw[k]))
                st.velocity_x, st.velocity_y = float(tvx[k]), float(tvy[k])
    sc.sdc_track_index = 0
    # tracks to predict: up to 8 moving agents near the SDC at the current step
    cands = []
    for idx, (tid, _, _, x, y, _, _, _, valid) in enumerate(tracks[1:], start=1):
        if valid[current_index] and valid[-1]:
            d = np.hypot(x[current_index] - ex[current_index], y[current_index] - ey[current_index])
            moved = np.hypot(x[-1] - x[current_index], y[-1] - y[current_index])
            if d < 40 and moved > 2.0:
                cands.append((d, idx, tid))
    cands.sort()
    for d, idx, _ in cands[:8]:
        sc.tracks_to_predict.add(track_index=idx, difficulty=0 if d < 20 else 1)
    if cands:
        sc.objects_of_interest.extend([0, int(cands[0][2])])
    center = np.array([ex[current_index], ey[current_index]])
    sc.map_features.extend(map_features(sim.town, MAP_OFFSET_M, center, MAP_RADIUS_M))
    sig = [s for s in signal_lanes(sim.town) if np.hypot(*(s[4] - center)) < MAP_RADIUS_M]
    for k in range(n_steps):
        dms = sc.dynamic_map_states.add()
        for fid, j, a, left, stop in sig:
            code = int(sim.signal_state[k, j, a])
            ls = dms.lane_states.add(lane=fid, state=lane_state(code, left))
            ls.stop_point.x, ls.stop_point.y = float(stop[0] + MAP_OFFSET_M[0]), float(stop[1] + MAP_OFFSET_M[1])
            ls.stop_point.z = 0.0
    return sc


def _context(g: GeneratedScene, name: str, labels_per_type: dict):
    ctx = wp.Context(name=name)
    cal = ctx.camera_calibrations.add(name=wp.CameraName.FRONT, width=FRONT_W, height=FRONT_H,
                                      rolling_shutter_direction=wp.CameraCalibration.GLOBAL_SHUTTER)
    cal.intrinsic.extend(list(FRONT_K) + [0.0] * 5)
    cal.extrinsic.transform.extend([1.0, 0.0, 0.0, FRONT_T[0], 0.0, 1.0, 0.0, FRONT_T[1], 0.0, 0.0, 1.0, FRONT_T[2],
                                    0.0, 0.0, 0.0, 1.0])
    ctx.stats.time_of_day = TIME_OF_DAY[g.spec.time_of_day]
    ctx.stats.location = LOCATION_NAMES[g.sim.town.location]
    ctx.stats.weather = "rain" if g.spec.weather == "rain" else "sunny"
    for typ, cnt in sorted(labels_per_type.items()):
        ctx.stats.laser_object_counts.add(type=typ, count=cnt)
    return ctx


def write_segment(root: Path, g: GeneratedScene, seed: int, renderer: Renderer | None) -> dict:
    """One perception segment file; returns its context name and byte count."""
    sim = g.sim
    t0 = g.spec.t0_us
    start_s = (t0 // 1_000_000) % 10000
    name = f"{int(_hex_id('seg', seed, g.spec.name), 16) % 10 ** 19}_{start_s:04d}_000_{start_s + 20:04d}_000"
    path = ensure_dir(Path(root) / "perception") / f"segment-{name}_with_camera_labels.tfrecord"
    n = int(round(g.spec.duration_s / DT_S))
    snaps = [snapshot(sim, k * DT_S) for k in range(n)]
    counts: dict = {}
    ids_seen: dict = {}
    for s in snaps:
        ex, ey, _, _ = ego_pose(sim, s.t_s)
        near = np.hypot(s.boxes[:, 0] - ex, s.boxes[:, 1] - ey) < LABEL_RANGE_M if len(s.ids) else []
        for aid, kind, ok in zip(s.ids, s.kinds, near):
            if ok:
                ids_seen[int(aid)] = LABEL_TYPE[kind]
    for typ in ids_seen.values():
        counts[typ] = counts.get(typ, 0) + 1
    ctx = _context(g, name, counts)
    feats = map_features(sim.town, MAP_OFFSET_M, np.array(ego_pose(sim, 0.0)[:2]), MAP_RADIUS_M)
    size = 0
    with TFRecordWriter(path) as w:
        for k, s in enumerate(snaps):
            t_s = k * DT_S
            x, y, yaw, v = ego_pose(sim, t_s)
            fr = wp.Frame(timestamp_micros=int(t0 + round(t_s * 1e6)))
            fr.context.CopyFrom(ctx)
            pose = _transform(float(x + MAP_OFFSET_M[0]), float(y + MAP_OFFSET_M[1]), float(yaw))
            fr.pose.transform.extend(pose)
            if renderer is not None:
                img = render_frame(renderer, sim, t_s, s)
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                ci = fr.images.add(name=wp.CameraName.FRONT, image=buf.tobytes())
                ci.pose.transform.extend(pose)
                wz = float(np.interp(t_s, sim.ego.hi["t"], sim.ego.hi["yaw_rate"]))
                ci.velocity.v_x, ci.velocity.v_y = float(v * np.cos(yaw)), float(v * np.sin(yaw))
                ci.velocity.w_z = wz
                ts = fr.timestamp_micros / 1e6
                ci.pose_timestamp, ci.shutter = ts, 0.005
                ci.camera_trigger_time, ci.camera_readout_done_time = ts - 0.01, ts + 0.02
            c, sn = np.cos(yaw), np.sin(yaw)
            for i in range(len(s.ids)):
                cx, cy, _, ayaw, L, W, H = s.boxes[i]
                dx, dy = cx - x, cy - y
                d = float(np.hypot(dx, dy))
                if d >= LABEL_RANGE_M:
                    continue
                lab = fr.laser_labels.add(type=LABEL_TYPE[s.kinds[i]], id=f"{_hex_id('obj', g.spec.name, s.ids[i])}")
                b = lab.box
                b.center_x, b.center_y, b.center_z = float(c * dx + sn * dy), float(-sn * dx + c * dy), float(H / 2)
                b.width, b.length, b.height = float(W), float(L), float(H)
                b.heading = float(wrap_angle(ayaw - yaw))
                vxw, vyw = s.velocity[i]
                lab.metadata.speed_x, lab.metadata.speed_y = float(c * vxw + sn * vyw), float(-sn * vxw + c * vyw)
                lab.num_lidar_points_in_box = int(max(1, round(4000.0 * L * H / max(d, 2.0) ** 2)))
                lab.num_top_lidar_points_in_box = lab.num_lidar_points_in_box
                lab.detection_difficulty_level = 1 if d < 40 else 2
                lab.tracking_difficulty_level = lab.detection_difficulty_level
            if k == 0:
                fr.map_features.extend(feats)
                fr.map_pose_offset.x, fr.map_pose_offset.y, fr.map_pose_offset.z = 0.0, 0.0, 0.0
            payload = fr.SerializeToString()
            w.write(payload)
            size += len(payload) + 16
    return {"name": name, "bytes": size, "path": str(path)}


class WaymoWriter:
    def __init__(self, root: Path, seed: int, render: bool = True):
        self.root = ensure_dir(Path(root))
        self.seed, self.render = seed, render
        self.explanations: list = []
        self.scenario_tags: list = []
        self.bytes = {"perception": 0, "scenario": 0}
        self.segments: list = []

    def renderer(self, g: GeneratedScene) -> Renderer | None:
        if not self.render:
            return None
        return cached_renderer(g.sim.town, self.seed, front_camera(), g.spec.time_of_day, g.spec.weather)

    def segment_part(self, g: GeneratedScene) -> dict:
        """Write one perception segment; returns what :meth:`merge_segment` needs."""
        info = write_segment(self.root, g, self.seed, self.renderer(g))
        info["explanations"] = explanation_records(g, info["name"], g.spec.t0_us)
        info["scenario_tags"] = scenario_records(g, info["name"], g.spec.t0_us)
        return info

    def merge_segment(self, info: dict) -> None:
        self.bytes["perception"] += info["bytes"]
        self.segments.append(info["name"])
        self.explanations += info["explanations"]
        self.scenario_tags += info["scenario_tags"]

    def add_segment(self, g: GeneratedScene) -> None:
        self.merge_segment(self.segment_part(g))

    def scenario_part(self, g: GeneratedScene, n_steps: int = 91) -> dict:
        """Serialised Scenario of one scene and its explanations (written later, in order, by :meth:`write_shards`)."""
        sid = _hex_id("womd", self.seed, g.spec.name)
        payload = scenario_proto(g, sid, n_steps=n_steps, current_index=min(10, n_steps - 1)).SerializeToString()
        return {"id": sid, "payload": payload, "explanations": explanation_records(g, sid, g.spec.t0_us),
                "scenario_tags": scenario_records(g, sid, g.spec.t0_us)}

    def write_shards(self, parts: list[dict]) -> None:
        out_dir = ensure_dir(self.root / "scenario")
        n_shards = max(1, -(-len(parts) // SCENARIOS_PER_SHARD))
        for i in range(n_shards):
            with TFRecordWriter(out_dir / f"training.tfrecord-{i:05d}-of-{n_shards:05d}") as w:
                for p in parts[i * SCENARIOS_PER_SHARD:(i + 1) * SCENARIOS_PER_SHARD]:
                    w.write(p["payload"])
                    self.bytes["scenario"] += len(p["payload"]) + 16
                    self.explanations += p["explanations"]
                    self.scenario_tags += p["scenario_tags"]

    def add_scenarios(self, scenes: list[GeneratedScene], n_steps: int = 91) -> None:
        self.write_shards([self.scenario_part(g, n_steps) for g in scenes])

    def close(self) -> dict:
        text = "".join(json.dumps(r) + "\n" for r in self.explanations)
        write_atomic(self.root / "explanations.jsonl", text.encode())
        text = "".join(json.dumps(r) + "\n" for r in self.scenario_tags)
        write_atomic(self.root / SCENARIO_TAGS_FILE, text.encode())
        return dict(self.bytes)
