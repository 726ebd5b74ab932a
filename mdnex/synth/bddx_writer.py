"""Write generated scenes as BDD-X clips: videos, BDD100K info files, the annotation CSV and splits.

``DIR/bddx/``:

* ``videos/<videoid>.mov``: the front camera of the synth renderer (:mod:`mdnex.synth.camera`),
  ``VIDEO_W`` x ``VIDEO_H`` at ``VIDEO_FPS`` frames/s, MPEG-4 Part 2 in a QuickTime container;
* ``info/<videoid>.json``: the BDD100K info layout (``startTime``/``endTime`` [ms], ``rideID``,
  ``locations`` and ``gps`` at 1 Hz with latitude/longitude [deg], speed [m/s] and course [deg
  clockwise from north], ``gyro`` and ``accelerometer`` at 10 Hz in the phone frame: x right,
  y forward, z up [rad/s, m/s^2]). The town frame (x east, y north) is placed on the WGS84 ellipsoid
  as the tangent plane at a fixed point per location (``GEO_ORIGIN_DEG``);
* ``BDD-X-Annotations_v1.csv``: the real CSV's columns (``Input.Video``, then
  ``Answer.<k>start/end/action/justification`` for k = 1..15, whole seconds), one row per clip,
  the actions being the scene's explanations (:mod:`mdnex.synth.explain`: what the expert does and
  the cause the simulator knows: a red light, a lead vehicle, a crossing pedestrian);
* ``train.txt`` / ``val.txt`` / ``test.txt``: ``<index>_<videoid>`` lines;
* ``scenario_tags.jsonl``: the staged interaction of each clip (as beside the other products).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from pathlib import Path

import cv2
import numpy as np

from mdnex.constants import DEFAULT_WHEELBASE_M
from mdnex.converters.bddx.info import geodetic_from_enu
from mdnex.errors import MdnexError
from mdnex.io.atomic import AtomicFile
from mdnex.paths import SCENARIO_TAGS_FILE, TMP_PREFIX
from mdnex.synth import scenarios
from mdnex.synth.camera import Camera, optical_to_body
from mdnex.synth.fileio import ensure_dir, write_atomic
from mdnex.synth.nuscenes_writer import cached_renderer
from mdnex.synth.scene import TIMES_OF_DAY, WEATHERS, GeneratedScene, SceneSpec, scenario_records
from mdnex.synth.snapshot import ego_pose, render_frame
from mdnex.synth.world import LOCATIONS

VIDEO_W, VIDEO_H = 640, 360
"""Half the BDD100K 1280 x 720 size: the converter's cost per frame, not the renderer's, is what the
benchmark measures, and a smaller frame keeps ``mdnex synth --formats bddx`` quick."""
VIDEO_FPS = 15.0
"""BDD100K records 30 frames/s; 15 keeps the rendering cost down and still needs resampling to 10 Hz."""
FOURCC = "mp4v"
VIDEO_SUFFIX = ".mov"
CAMERA_K = (457.0, 457.0, VIDEO_W / 2, VIDEO_H / 2)     # ~70 deg horizontal field of view
CAMERA_T = np.array([1.7, 0.0, 1.35])                   # behind the windscreen, from the rear axle [m]
IMU_HZ = 10
FIX_HZ = 1
GEO_ORIGIN_DEG = {"singapore-onenorth": (37.8716, -122.2727), "boston-seaport": (40.7580, -73.9855),
                  "singapore-hollandvillage": (37.7749, -122.4194), "singapore-queenstown": (37.3382, -121.8863)}
"""Where each synth town lies on the ellipsoid (Bay Area and New York, where BDD100K was recorded)."""
T_BASE_US = 1_520_000_000_000_000
CSV_NAME = "BDD-X-Annotations_v1.csv"
MAX_ACTIONS = 15
SPLIT_SHARES = (("train", 0.8), ("val", 0.1), ("test", 0.1))
SPLIT_FILES = {"train": "train.txt", "val": "val.txt", "test": "test.txt"}
G_MPS2 = 9.80665


def camera() -> Camera:
    fx, fy, cx, cy = CAMERA_K
    return Camera(K=np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), R=optical_to_body(), t=CAMERA_T,
                  width=VIDEO_W, height=VIDEO_H)


def scene_specs(n: int, seed: int, duration_s: float) -> list[SceneSpec]:
    """``n`` BDD-X clip specs, deterministic in seed (their own random streams: the other products'
    scenes do not change when BDD-X clips are added)."""
    rng = np.random.default_rng([seed, 4])
    mix = scenarios.assign(n, np.random.default_rng([seed, 4, 5]))
    out = []
    for i in range(n):
        w = WEATHERS[int(rng.choice(3, p=[0.6, 0.25, 0.15]))]
        tod = TIMES_OF_DAY[int(rng.choice(3, p=[0.65, 0.15, 0.2]))]
        out.append(SceneSpec(index=i, name=f"bddx-{i:04d}", location=LOCATIONS[i % len(LOCATIONS)],
                             seed=int(rng.integers(2 ** 31)), duration_s=duration_s,
                             t0_us=int(T_BASE_US + i * 3_600_000_000 + rng.integers(1e6) * 1000),
                             weather=w, time_of_day=tod, scenario=mix[i]))
    return out


def video_id(seed: int, name: str) -> str:
    """A BDD100K-style video id (``xxxxxxxx-xxxxxxxx``)."""
    h = hashlib.md5(f"bddx|{seed}|{name}".encode()).hexdigest()
    return f"{h[:8]}-{h[8:16]}"


def _course_deg(yaw_rad) -> np.ndarray:
    return np.mod(90.0 - np.degrees(yaw_rad), 360.0)


def info_record(g: GeneratedScene, vid: str, start_ms: int) -> dict:
    """The clip's BDD100K info object (see the module notes)."""
    sim, dur = g.sim, g.spec.duration_s
    lat0, lon0 = GEO_ORIGIN_DEG[g.spec.location]
    tf = np.arange(0, int(np.floor(dur * FIX_HZ + 1e-9)) + 1) / FIX_HZ
    x, y, yaw, v = ego_pose(sim, tf)
    lat, lon = geodetic_from_enu(x, y, lat0, lon0)
    course = _course_deg(yaw)
    locs, gps = [], []
    for k, t in enumerate(tf):
        ms = int(start_ms + round(t * 1000))
        locs.append({"timestamp": ms, "latitude": round(float(lat[k]), 8), "longitude": round(float(lon[k]), 8),
                     "speed": round(float(v[k]), 3), "course": round(float(course[k]), 2), "accuracy": 5.0})
        gps.append({"timestamp": ms, "latitude": round(float(lat[k]), 8), "longitude": round(float(lon[k]), 8),
                    "altitude": 12.0, "speed": round(float(v[k]), 3), "horizontal accuracy": 5.0,
                    "vertical accuracy": 8.0})
    ti = np.arange(0, int(np.floor(dur * IMU_HZ + 1e-9)) + 1) / IMU_HZ
    hi = sim.ego.hi
    wz = np.interp(ti, hi["t"], hi["yaw_rate"])
    ax = np.interp(ti, hi["t"], hi["a"])
    vv = np.interp(ti, hi["t"], hi["v"])
    gyro = [{"timestamp": int(start_ms + round(t * 1000)), "x": 0.0, "y": 0.0, "z": round(float(w), 5)}
            for t, w in zip(ti, wz)]
    acc = [{"timestamp": int(start_ms + round(t * 1000)), "x": round(float(-vk * wk), 4), "y": round(float(a), 4),
            "z": G_MPS2} for t, a, vk, wk in zip(ti, ax, vv, wz)]
    ride = hashlib.md5(f"ride|{vid}".encode()).hexdigest()
    return {"startTime": int(start_ms), "endTime": int(start_ms + round(dur * 1000)), "rideID": ride,
            "id": vid, "filename": f"/{vid}{VIDEO_SUFFIX}", "timelapse": False,
            "locations": locs, "gps": gps, "gyro": gyro, "accelerometer": acc}


def annotation_actions(g: GeneratedScene) -> list[tuple[int, int, str, str]]:
    """(start s, end s, action, justification) in whole seconds as BDD-X annotators wrote them."""
    out = []
    for e in g.explanations:
        s, t = int(round(e.start_s)), int(round(e.end_s))
        if t <= s or len(out) == MAX_ACTIONS:
            continue
        out.append((s, t, e.action[:1].upper() + e.action[1:], e.justification.rstrip(".") + "."))
    return out


def write_video(path: Path, g: GeneratedScene, seed: int) -> int:
    """Render the clip at ``VIDEO_FPS`` into ``path`` (temp file + rename). Returns its size [bytes]."""
    town = g.sim.town
    r = cached_renderer(town, seed, camera(), g.spec.time_of_day, g.spec.weather)
    tmp = path.with_name(f"{TMP_PREFIX}{path.stem}-{os.getpid()}{VIDEO_SUFFIX}")
    w = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*FOURCC), VIDEO_FPS, (VIDEO_W, VIDEO_H))
    if not w.isOpened():
        raise MdnexError(path, f"OpenCV cannot write {FOURCC} video")
    try:
        n = int(round(g.spec.duration_s * VIDEO_FPS))
        for j in range(n):
            w.write(render_frame(r, g.sim, j / VIDEO_FPS))
    finally:
        w.release()
    try:
        AtomicFile(path, tmp).commit()
    except OSError as e:
        raise MdnexError(path, f"cannot write: {e.strerror or e}") from None
    return path.stat().st_size


def clip_part(g: GeneratedScene, root: Path, seed: int, render: bool) -> dict:
    """Write one clip's video and info file; return what the merge step needs."""
    vid = video_id(seed, g.spec.name)
    start_ms = g.spec.t0_us // 1000
    size = {"info": write_atomic(ensure_dir(root / "info") / f"{vid}.json",
                                 json.dumps(info_record(g, vid, start_ms), separators=(",", ":")).encode())}
    if render:
        size["videos"] = write_video(ensure_dir(root / "videos") / f"{vid}{VIDEO_SUFFIX}", g, seed)
    return {"index": g.spec.index, "video_id": vid, "actions": annotation_actions(g),
            "scenario": scenario_records(g, vid, start_ms * 1000), "bytes": size}


def _csv_bytes(parts: list[dict]) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow(["Input.Video"] + [f"Answer.{k}{f}" for k in range(1, MAX_ACTIONS + 1)
                                  for f in ("start", "end", "action", "justification")])
    for p in parts:
        cells = [f"videos/{p['video_id']}{VIDEO_SUFFIX}"]
        for s, t, act, why in p["actions"]:
            cells += [str(s), str(t), act, why]
        cells += [""] * (1 + 4 * MAX_ACTIONS - len(cells))
        w.writerow(cells)
    return buf.getvalue().encode("utf-8")


def merge(root: Path, parts: list[dict], seed: int) -> dict:
    """The CSV, the split files and the scenario tags of all clips. Returns bytes per file kind."""
    root = ensure_dir(root)
    parts = sorted(parts, key=lambda p: p["index"])
    sizes = {"csv": write_atomic(root / CSV_NAME, _csv_bytes(parts))}
    n = len(parts)
    order = np.random.default_rng([seed, 4, 6]).permutation(n)
    # at least one test clip from 2 clips on and one val clip from 3 on, so a small world still scores
    n_test = max(int(round(SPLIT_SHARES[2][1] * n)), int(n >= 2))
    n_val = max(int(round(SPLIT_SHARES[1][1] * n)), int(n >= 3))
    split_of = {}
    for rank, i in enumerate(order):
        split_of[int(i)] = "test" if rank < n_test else "val" if rank < n_test + n_val else "train"
    for split, name in SPLIT_FILES.items():
        lines = [f"{k + 1}_{p['video_id']}" for k, p in enumerate(parts) if split_of[k] == split]
        sizes[split] = write_atomic(root / name, ("\n".join(lines) + ("\n" if lines else "")).encode())
    tags = "".join(json.dumps(r, sort_keys=True) + "\n" for p in parts for r in p["scenario"])
    sizes["scenario_tags"] = write_atomic(root / SCENARIO_TAGS_FILE, tags.encode())
    for p in parts:
        for k, v in p["bytes"].items():
            sizes[k] = sizes.get(k, 0) + v
    return sizes


WHEELBASE_M = DEFAULT_WHEELBASE_M
"""The clips' ego wheelbase: the converter's default vehicle (BDD-X does not say which car drove)."""

__all__ = ["scene_specs", "clip_part", "merge", "info_record", "annotation_actions", "video_id", "WHEELBASE_M"]
