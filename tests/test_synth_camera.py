"""Camera frames are rendered through the calibration written to the tables."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mdnex.synth.camera import Camera, Renderer, _clip_near, optical_to_body, static_scene
from mdnex.synth.nuscenes_writer import camera
from mdnex.synth.run import SynthConfig, synthesize
from mdnex.synth.world import build_town


def _rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_cam")
    synthesize(out, SynthConfig(scenes=2, seed=11, formats=("nuscenes",), segment_s=6.0))
    return out / "nuscenes"


def test_annotated_agents_appear_where_the_tables_project_them(root):
    t = {n: {r["token"]: r for r in json.loads((root / "v1.0-synth" / f"{n}.json").read_text())}
         for n in ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sample_annotation")}
    anns_by_sample: dict = {}
    for a in t["sample_annotation"].values():
        anns_by_sample.setdefault(a["sample_token"], []).append(a)
    checked = 0
    for sd in t["sample_data"].values():
        if not sd["is_key_frame"] or "CAM_FRONT" not in sd["filename"]:
            continue
        img = cv2.imread(str(root / sd["filename"]))
        ep, cs = t["ego_pose"][sd["ego_pose_token"]], t["calibrated_sensor"][sd["calibrated_sensor_token"]]
        K = np.array(cs["camera_intrinsic"])
        boxes = []
        for a in anns_by_sample.get(sd["sample_token"], []):
            w, l, h = a["size"]
            # box corners -> global -> ego -> camera, with the devkit's conventions ([w, x, y, z], sensor->ego)
            dx, dy, dz = np.meshgrid([-l / 2, l / 2], [-w / 2, w / 2], [-h / 2, h / 2])
            corners = np.stack([dx.ravel(), dy.ravel(), dz.ravel()], 1) @ _rot(a["rotation"]).T + a["translation"]
            ego = (corners - ep["translation"]) @ _rot(ep["rotation"])
            cam = (ego - cs["translation"]) @ _rot(cs["rotation"])
            if (cam[:, 2] < 2.0).any() or np.linalg.norm(a["translation"][:2] - np.array(ep["translation"][:2])) > 40:
                continue
            uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
            u0, v0 = np.clip(uv.min(0), 0, [1599, 899]).astype(int)
            u1, v1 = np.clip(uv.max(0), 0, [1599, 899]).astype(int)
            boxes.append((float(cam[:, 2].min()), (u0, v0, u1, v1), a))
        boxes.sort(key=lambda b: b[0])
        for k, (_, (u0, v0, u1, v1), a) in enumerate(boxes):
            if (u1 - u0) < 12 or (v1 - v0) < 12 or u0 == 0 or v0 == 0 or u1 == 1599 or v1 == 899:
                continue  # tiny, or cut by the image border (the centre pixel is then often its glass)
            # an agent half hidden behind a nearer one cannot fill its box
            hidden = sum(max(0, min(u1, b[2]) - max(u0, b[0])) * max(0, min(v1, b[3]) - max(v0, b[1]))
                         for _, b, _ in boxes[:k])
            if hidden > 0.3 * (u1 - u0) * (v1 - v0):
                continue
            patch = img[v0:v1, u0:u1].reshape(-1, 3).astype(int)
            # the agent's flat-shaded faces fill a good part of its projected box
            centre = img[(v0 + v1) // 2, (u0 + u1) // 2].astype(int)
            similar = (np.abs(patch - centre).sum(1) < 40).mean()
            assert similar > 0.1, f"{sd['filename']}: nothing drawn where {a['token']} projects"
            checked += 1
    assert checked >= 3


def test_near_plane_clipping_and_no_agent_frames():
    town = build_town("singapore-onenorth", 2)
    scene = static_scene(town, 2)
    r = Renderer(scene, camera(), "night", "rain")
    lane = next(l for l in town.lanes if l.junction < 0 and l.length_m > 60)
    x, y = lane.xy[20]
    yaw = float(np.arctan2(*(lane.xy[21] - lane.xy[20])[::-1]))
    img = r.render((x, y, yaw), np.zeros((0, 7)), [], {})
    assert img.shape == (900, 1600, 3) and img.dtype == np.uint8
    # the road under the camera reaches the bottom rows (a quad crossing the near plane was clipped, not dropped)
    assert np.abs(img[-5].astype(int) - np.array(r.colors["ground"])).sum(1).mean() > 5
    q = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 2.0], [0.0, 1.0, 2.0]])
    c = _clip_near(q, 0.5)
    assert (c[:, 2] >= 0.5 - 1e-12).all() and len(c) == 4


def test_waymo_style_camera_frame():
    town = build_town("boston-seaport", 2)
    cam = Camera(K=np.array([[2044.51, 0, 949.57], [0, 2044.51, 633.24], [0, 0, 1.0]]), R=optical_to_body(),
                 t=np.array([1.539, -0.024, 2.115]), width=1920, height=1280)
    r = Renderer(static_scene(town, 2), cam)
    lane = next(l for l in town.lanes if l.junction < 0 and l.length_m > 60)
    x, y = lane.xy[10]
    yaw = float(np.arctan2(*(lane.xy[11] - lane.xy[10])[::-1]))
    car = np.array([[x + 15 * np.cos(yaw), y + 15 * np.sin(yaw), 0.0, yaw, 4.5, 1.8, 1.5]])
    a = r.render((x, y, yaw), car, ["car"], {})
    b = r.render((x, y, yaw), np.zeros((0, 7)), [], {})
    diff = np.abs(a.astype(int) - b.astype(int)).sum(2) > 30
    vs, us = np.nonzero(diff)
    assert diff.sum() > 2000
    # a car 15 m straight ahead appears near the principal point column, below the horizon row
    assert abs(np.median(us) - 949.57) < 150 and np.median(vs) > 633
