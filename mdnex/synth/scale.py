"""``mdnex synth --scale``: full-size raw tables without blobs, to measure the converters at dataset scale.

Two modes:

- ``trainval``: a nuScenes dataroot with the tables of v1.0-trainval at its rates (850 scenes by
  default). Besides the CAM_FRONT and LIDAR_TOP keyframes of the ordinary world, every scene has
  ``sample_data`` rows for all 12 sensors of the nuScenes car, sweeps included: 6 cameras at
  12 Hz (every 6th frame a keyframe), 5 radars at 13 Hz (the frame nearest each sample is its
  keyframe) and LIDAR_TOP at 20 Hz (every 10th sweep a keyframe, at the sample time), each row
  with its own ``ego_pose``; 12 ``calibrated_sensor`` rows per scene; agents annotated out to
  :data:`ANNOTATION_RANGE_M` (a lidar's reach rather than the 55 m of the ordinary world). No
  images or point clouds are written: every ``filename`` names a file that does not exist,
  except the empty LIDAR_TOP keyframe placeholders; ``synth.json`` says so (``scale``). CAN bus,
  maps, explanations and scenario tags are written as usual.
- ``womd``: WOMD Scenario shards only (no perception segments, no images), 2,000 by default.

Tables are streamed to disk scene by scene in order, so memory stays flat for any scene count;
the files are identical for any worker count.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from mdnex.errors import MdnexError
from mdnex.io.tfrecord import TFRecordWriter
from mdnex.parallel import run_items
from mdnex.paths import SYNTH_MANIFEST, TMP_PREFIX
from mdnex.synth.camera import optical_to_body
from mdnex.synth.fileio import ensure_dir, write_json
from mdnex.synth.nuscenes_writer import CAM_K, HEIGHT, VERSION, WIDTH, NuScenesWriter, _quat_yaw, _rot_to_quat
from mdnex.synth.nuscenes_writer import scene_numbers as nuscenes_scene_numbers
from mdnex.synth.run import _work, render_reference
from mdnex.synth.scene import generate, scene_specs, town_for
from mdnex.synth.snapshot import ego_pose
from mdnex.synth.waymo_writer import SCENARIOS_PER_SHARD, WaymoWriter

MODES = {"trainval": 850, "womd": 2000}
"""Scale mode -> default scene count (v1.0-trainval scenes; WOMD scenarios)."""
ANNOTATION_RANGE_M = 100.0
CAM_HZ, RADAR_HZ, LIDAR_HZ = 12, 13, 20
CAM_KEY_EVERY, LIDAR_KEY_EVERY = 6, 10
CAM_BACK_K = np.array([[809.2209905677063, 0.0, 829.2196003259838], [0.0, 809.2209905677063, 481.77842384512485],
                       [0.0, 0.0, 1.0]])
# channel -> (translation [m] in the ego frame, yaw [deg], trigger offset after the CAM_FRONT frame [us])
CAMERAS = {
    "CAM_FRONT_RIGHT": ((1.5508, -0.4936, 1.4958), -55.0, 8_000),
    "CAM_BACK_RIGHT": ((1.0149, -0.4805, 1.5624), -110.0, 21_000),
    "CAM_BACK": ((0.0283, 0.0035, 1.5796), 180.0, 25_000),
    "CAM_BACK_LEFT": ((1.0357, 0.4843, 1.5910), 110.0, 29_000),
    "CAM_FRONT_LEFT": ((1.5239, 0.4946, 1.5093), 55.0, 42_000),
}
RADARS = {
    "RADAR_FRONT": ((3.412, 0.0, 0.5), 0.0, 0),
    "RADAR_FRONT_LEFT": ((2.422, 0.800, 0.78), 90.0, 15_000),
    "RADAR_FRONT_RIGHT": ((2.422, -0.800, 0.77), -90.0, 30_000),
    "RADAR_BACK_LEFT": ((-0.562, 0.628, 0.53), 180.0, 45_000),
    "RADAR_BACK_RIGHT": ((-0.562, -0.618, 0.53), 180.0, 60_000),
}
STREAMED = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sample_annotation", "instance")
"""Tables written scene by scene; the small global ones (log, map, sensor, ...) are written at the end."""
NUSCENES_WHEELBASE_M = 2.588
T_BASE_US = {"nuscenes": 1_533_100_000_000_000, "womd": 1_560_000_000_000_000}


def per_scene_rates(duration_s: float = 20.0) -> dict:
    """Rows per scene of a ``trainval`` scale scene of ``duration_s`` seconds, by table (annotations vary)."""
    n_cam = int(round(duration_s * CAM_HZ))
    n_sd = 6 * n_cam + 5 * int(round(duration_s * RADAR_HZ)) + int(round(duration_s * LIDAR_HZ))
    return {"sample": -(-n_cam // CAM_KEY_EVERY), "sample_data": n_sd, "ego_pose": n_sd, "calibrated_sensor": 12,
            "scene": 1}


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


class _ScaleWriter(NuScenesWriter):
    annotation_range_m = ANNOTATION_RANGE_M


def _fragment(rows: list) -> str:
    """The rows as they appear inside the table's JSON list (the format of ``write_json(indent=0)``)."""
    return json.dumps(rows, indent=0, separators=(",", ":"))[2:-2] if rows else ""


def _sensor_rows(w: NuScenesWriter, name: str, logfile: str, channel: str, ts: np.ndarray, key: np.ndarray,
                 sample_of: np.ndarray, sample_tok: list, cs_tok: str, tokens: list, sim, t0_us: int) -> tuple:
    """sample_data rows (prev/next chained) and their ego_poses of one channel of one scene."""
    cam = channel.startswith("CAM")
    ext = "jpg" if cam else "pcd.bin" if channel == "LIDAR_TOP" else "pcd"
    x, y, yaw, _ = ego_pose(sim, (ts - t0_us) / 1e6)
    sd, ep = [], []
    n = len(ts)
    for i in range(n):
        t = int(ts[i])
        folder = "samples" if key[i] else "sweeps"
        sd.append({"token": tokens[i], "sample_token": sample_tok[int(sample_of[i])], "ego_pose_token": tokens[i],
                   "calibrated_sensor_token": cs_tok, "filename": f"{folder}/{channel}/{logfile}__{channel}__{t}.{ext}",
                   "fileformat": "jpg" if cam else "pcd", "width": WIDTH if cam else 0,
                   "height": HEIGHT if cam else 0, "timestamp": t, "is_key_frame": bool(key[i]),
                   "next": tokens[i + 1] if i + 1 < n else "", "prev": tokens[i - 1] if i > 0 else ""})
        ep.append({"token": tokens[i], "timestamp": t, "rotation": _quat_yaw(float(yaw[i])),
                   "translation": [float(x[i]), float(y[i]), 0.0]})
    return sd, ep


def _trainval_scene(item: tuple) -> dict:
    """One scene: the ordinary writer's rows (no images), plus the other sensors' rows; as JSON fragments."""
    spec, number, root, seed = item
    g = generate(spec, town_for(spec.location, seed), NUSCENES_WHEELBASE_M)
    w = _ScaleWriter(root, seed, render=False)
    w.add_scene(g, number)
    t, sim, name = w.t, g.sim, f"scene-{number:04d}"
    logfile = t["log"][0]["logfile"]
    cs_lid = w.tok("calibrated_sensor", name, "LIDAR_TOP")
    sample_tok = [r["token"] for r in t["sample"]]
    sample_us = np.array([r["timestamp"] for r in t["sample"]], np.int64)
    n_s = len(sample_us)
    # LIDAR_TOP: 20 Hz from the first sample; keyframes keep the ordinary writer's tokens and poses
    t["sample_data"] = [r for r in t["sample_data"] if r["calibrated_sensor_token"] != cs_lid]
    n_lid = int(round(spec.duration_s * LIDAR_HZ))
    lid_ts = sample_us[0] + np.arange(n_lid, dtype=np.int64) * (1_000_000 // LIDAR_HZ)
    lid_key = (np.arange(n_lid) % LIDAR_KEY_EVERY == 0) & (np.arange(n_lid) // LIDAR_KEY_EVERY < n_s)
    nxt = np.minimum(np.searchsorted(sample_us, lid_ts), n_s - 1)
    lid_tok = [w.tok("sample_data", name, "LIDAR_TOP", m // LIDAR_KEY_EVERY) if lid_key[m]
               else w.tok("sample_data", name, "LIDAR_TOP", "sweep", m) for m in range(n_lid)]
    sd, ep = _sensor_rows(w, name, logfile, "LIDAR_TOP", lid_ts, lid_key, nxt, sample_tok, cs_lid, lid_tok, sim,
                          spec.t0_us)
    t["sample_data"] += sd
    t["ego_pose"] += [e for e, k in zip(ep, lid_key) if not k]   # keyframe poses are already there
    # the other 5 cameras (12 Hz) and the 5 radars (13 Hz)
    n_cam = int(round(spec.duration_s * CAM_HZ))
    cam_us = spec.t0_us + np.round(np.arange(n_cam) / CAM_HZ * 1e6).astype(np.int64)
    for channel, (trans, yaw_deg, offset_us) in list(CAMERAS.items()) + list(RADARS.items()):
        cs = w.tok("calibrated_sensor", name, channel)
        if channel.startswith("CAM"):
            rot = _rot_to_quat(_rz(yaw_deg) @ optical_to_body())
            K = CAM_BACK_K if channel == "CAM_BACK" else CAM_K
            t["calibrated_sensor"].append({"token": cs, "sensor_token": w.tok("sensor", channel),
                                           "translation": list(trans), "rotation": rot,
                                           "camera_intrinsic": K.tolist()})
            ts = cam_us + offset_us
            j = np.arange(n_cam)
            key = j % CAM_KEY_EVERY == 0
            sample_of = np.where(key, j // CAM_KEY_EVERY, np.searchsorted(sample_us, ts))
        else:
            t["calibrated_sensor"].append({"token": cs, "sensor_token": w.tok("sensor", channel),
                                           "translation": list(trans), "rotation": _quat_yaw(np.radians(yaw_deg)),
                                           "camera_intrinsic": []})
            n_r = int(round(spec.duration_s * RADAR_HZ))
            ts = spec.t0_us + offset_us + np.round(np.arange(n_r) / RADAR_HZ * 1e6).astype(np.int64)
            nearest = np.abs(ts[None, :] - sample_us[:, None]).argmin(axis=1)   # per sample, its radar frame
            key = np.zeros(n_r, bool)
            key[nearest] = True
            sample_of = np.searchsorted(sample_us, ts)
            sample_of[nearest] = np.arange(n_s)
        sample_of = np.minimum(sample_of, n_s - 1)
        toks = [w.tok("sample_data", name, channel, i) for i in range(len(ts))]
        sd, ep = _sensor_rows(w, name, logfile, channel, ts, key, sample_of, sample_tok, cs, toks, sim, spec.t0_us)
        t["sample_data"] += sd
        t["ego_pose"] += ep
    return {"frag": {k: _fragment(t[k]) for k in STREAMED}, "rows": {k: len(t[k]) for k in STREAMED},
            "log": t["log"], "explanations": w.explanations, "scenario_tags": w.scenario_tags,
            "bytes": w.bytes, "towns": sorted(w.towns), "render_ref": (name, render_reference("nuscenes", g, seed,
                                                                                           False))}


class _TableStreams:
    """One open JSON list file per streamed table, written in order and renamed into place at the end."""

    def __init__(self, folder: Path, names: tuple):
        self.folder = folder
        self.files = {n: open(folder / f"{TMP_PREFIX}stream-{n}.json", "w", encoding="utf-8") for n in names}
        self.first = dict.fromkeys(names, True)
        for f in self.files.values():
            f.write("[")

    def add(self, name: str, fragment: str) -> None:
        if fragment:
            self.files[name].write("\n" if self.first[name] else ",\n")
            self.files[name].write(fragment)
            self.first[name] = False

    def close(self) -> int:
        size = 0
        for n, f in self.files.items():
            f.write("]" if self.first[n] else "\n]")
            f.close()
            os.replace(self.folder / f"{TMP_PREFIX}stream-{n}.json", self.folder / f"{n}.json")
            size += (self.folder / f"{n}.json").stat().st_size
        return size


def _in_order(results, key):
    """Yield results in item order although workers finish out of order (holds only the early ones)."""
    held, nxt = {}, 0
    for item, res in results:
        if isinstance(res, MdnexError):
            raise res
        if isinstance(res, Exception):
            raise MdnexError(key(item), f"generation failed: {type(res).__name__}: {res}") from res
        held[item[0].index] = (item, res)
        while nxt in held:
            yield held.pop(nxt)
            nxt += 1


def synthesize_trainval(out: Path, scenes: int, seed: int, workers: int = 1, tick=None) -> dict:
    """Write ``out/nuscenes`` (v1.0-synth tables at v1.0-trainval rates, no blobs) and ``out/synth.json``."""
    out = ensure_dir(Path(out))
    tick = tick or (lambda *a: None)
    summary: dict = {"seed": seed, "scenes": scenes, "formats": ["nuscenes"], "scale": scale_block("trainval")}
    if not (out / SYNTH_MANIFEST).exists():
        write_json(out / SYNTH_MANIFEST, dict(summary, complete=False), indent=2)
    root = out / "nuscenes"
    main = NuScenesWriter(root, seed, render=False)
    specs = scene_specs("nuscenes", scenes, seed, 20.0, T_BASE_US["nuscenes"])
    items = [(sp, num, root, seed) for sp, num in zip(specs, nuscenes_scene_numbers(scenes))]
    t0 = time.perf_counter()
    streams = _TableStreams(ensure_dir(root / VERSION), STREAMED)
    rows = dict.fromkeys(STREAMED, 0)
    refs = {}
    try:
        for item, part in _in_order(run_items(_trainval_scene, items, workers=workers), lambda it: it[0].name):
            for k in STREAMED:
                streams.add(k, part["frag"][k])
                rows[k] += part["rows"][k]
            main.t["log"] += part["log"]
            main.explanations += part["explanations"]
            main.scenario_tags += part["scenario_tags"]
            for k, v in part["bytes"].items():
                main.bytes[k] += v
            for loc in part["towns"]:
                main.towns.setdefault(loc, town_for(loc, seed))
            refs[part["render_ref"][0]] = part["render_ref"][1]
            tick("nuscenes", item[0].name)
    except BaseException:
        for f in streams.files.values():
            f.close()
        raise
    gen_s = time.perf_counter() - t0
    sizes = main.close()   # log, map, small tables, maps, explanations; the streamed tables replace its empty ones
    sensors = [{"token": main.tok("sensor", ch), "channel": ch, "modality": mod} for ch, mod in
               [("CAM_FRONT", "camera"), *((c, "camera") for c in CAMERAS), ("LIDAR_TOP", "lidar"),
                *((r, "radar") for r in RADARS)]]
    write_json(root / VERSION / "sensor.json", sensors, indent=0)
    sizes["tables"] = streams.close() + sum((root / VERSION / f"{n}.json").stat().st_size
                                             for n in main.t if n not in STREAMED)
    rows.update(log=len(main.t["log"]), sensor=len(sensors))
    summary["nuscenes"] = {"bytes": sizes, "rows": rows}
    summary["render"] = dict(sorted(refs.items()))
    write_json(out / SYNTH_MANIFEST, summary, indent=2)
    summary["generate_seconds"] = round(gen_s, 2)
    return summary


def _womd_scenario(item: tuple) -> dict:
    spec, _, root, seed = item
    return _work(("womd", spec, None, root, seed, False, 91))


def synthesize_womd(out: Path, scenarios: int, seed: int, workers: int = 1, tick=None) -> dict:
    """Write ``out/waymo/scenario`` (WOMD Scenario shards, 8 per file), its labels and ``out/synth.json``."""
    out = ensure_dir(Path(out))
    tick = tick or (lambda *a: None)
    summary: dict = {"seed": seed, "scenes": scenarios, "formats": ["waymo"], "scale": scale_block("womd")}
    if not (out / SYNTH_MANIFEST).exists():
        write_json(out / SYNTH_MANIFEST, dict(summary, complete=False), indent=2)
    ww = WaymoWriter(out / "waymo", seed, render=False)
    shard_dir = ensure_dir(out / "waymo" / "scenario")
    specs = scene_specs("womd", scenarios, seed, 9.0, T_BASE_US["womd"])
    items = [(sp, None, out, seed) for sp in specs]
    n_shards = max(1, -(-scenarios // SCENARIOS_PER_SHARD))
    t0 = time.perf_counter()
    refs, shard, writer = {}, -1, None
    try:
        for k, (item, part) in enumerate(_in_order(run_items(_womd_scenario, items, workers=workers),
                                                   lambda it: it[0].name)):
            if k // SCENARIOS_PER_SHARD != shard:
                if writer is not None:
                    writer.close()
                shard = k // SCENARIOS_PER_SHARD
                writer = TFRecordWriter(shard_dir / f"training.tfrecord-{shard:05d}-of-{n_shards:05d}")
            writer.write(part["payload"])
            ww.bytes["scenario"] += len(part["payload"]) + 16
            ww.explanations += part["explanations"]
            ww.scenario_tags += part["scenario_tags"]
            refs[part["render_ref"][0]] = part["render_ref"][1]
            tick("womd", item[0].name)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
    summary["waymo"] = {"bytes": ww.close(), "segments": 0, "scenarios": scenarios}
    summary["render"] = dict(sorted(refs.items()))
    write_json(out / SYNTH_MANIFEST, summary, indent=2)
    summary["generate_seconds"] = round(time.perf_counter() - t0, 2)
    return summary


def scale_block(mode: str) -> dict:
    """The ``scale`` entry of ``synth.json``: what the mode writes and which files are absent."""
    if mode == "womd":
        return {"mode": "womd", "products": ["womd"], "images": False}
    return {"mode": "trainval", "images": False, "annotation_range_m": ANNOTATION_RANGE_M,
            "channels": {"CAM_FRONT": CAM_HZ, **dict.fromkeys(CAMERAS, CAM_HZ), "LIDAR_TOP": LIDAR_HZ,
                         **dict.fromkeys(RADARS, RADAR_HZ)},
            "blobs": "not written: every sample_data filename names a missing file, except the empty "
                     "LIDAR_TOP keyframe placeholders"}


def synthesize_scale(out: Path, mode: str, scenes: int | None = None, seed: int = 0, workers: int = 1,
                     tick=None) -> dict:
    """Run a scale mode (``trainval`` or ``womd``); ``scenes`` defaults to the mode's full size."""
    if mode not in MODES:
        raise MdnexError("--scale", f"unknown scale mode {mode!r}; choose one of {', '.join(MODES)}")
    n = MODES[mode] if scenes is None else int(scenes)
    if n < 1:
        raise MdnexError("--scenes", "must be >= 1")
    fn = synthesize_trainval if mode == "trainval" else synthesize_womd
    return fn(Path(out), n, seed, workers=workers, tick=tick)


__all__ = ["MODES", "ANNOTATION_RANGE_M", "synthesize_scale", "per_scene_rates", "scale_block"]
