"""A compact, per-worker index of the nuScenes tables: only what the selected scenes need.

Small tables (scene, log, sensor, calibrated_sensor, category, instance, sample) are kept
as dicts. The large ones are streamed once and reduced to numpy columns: ``sample_data``
to the CAM_FRONT and LIDAR_TOP rows of the selected scenes, ``ego_pose`` to the poses
those rows reference, ``sample_annotation`` to the selected scenes' boxes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdnex.errors import MdnexError
from mdnex.converters.nuscenes.jsonstream import iter_records

CAMERA_CHANNEL = "CAM_FRONT"
POSE_CHANNEL = "LIDAR_TOP"
VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test", "v1.0-synth")
REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log",
                   "category", "instance", "sample_annotation")
"""``v1.0-test`` ships empty annotation tables; a missing file is an error, an empty list is not."""


_BLOB_TIME = re.compile(r"__(\d{10,})\.[A-Za-z0-9.]+$")


def blob_timestamp_us(filename: str) -> int | None:
    """Timestamp [us] in a nuScenes blob name ``{logfile}__{CHANNEL}__{timestamp_us}.{ext}``, else None."""
    m = _BLOB_TIME.search(str(filename))
    return int(m.group(1)) if m else None


def _load(path: Path) -> list[dict]:
    return list(iter_records(path))


def _need(rec: dict, keys: tuple[str, ...], path: Path) -> None:
    missing = [k for k in keys if k not in rec]
    if missing:
        raise MdnexError(path, f"record {rec.get('token', '?')} lacks {missing}")


@dataclass
class SampleDataRows:
    """Columns of kept sample_data rows of one channel, sorted by (scene, timestamp)."""

    token: np.ndarray           # (K,) S32
    scene: np.ndarray           # (K,) int32 scene row
    timestamp_us: np.ndarray    # (K,) int64
    ego_pose: np.ndarray        # (K,) S32 ego_pose token
    calibrated_sensor: np.ndarray  # (K,) S32
    filename: np.ndarray        # (K,) object (str)
    is_key_frame: np.ndarray    # (K,) bool
    size_px: np.ndarray         # (K, 2) int32 width, height (0 where the table gives none)

    def of_scene(self, scene_row: int) -> slice:
        lo, hi = np.searchsorted(self.scene, [scene_row, scene_row + 1])
        return slice(int(lo), int(hi))


class NuScenesIndex:
    """What the converter reads of ``{dataroot}/{version}/``; build once per worker."""

    def __init__(self, dataroot: str | Path, version: str, scene_names: list[str] | None = None):
        self.dataroot = Path(dataroot)
        self.version = version
        self.table_dir = self.dataroot / version
        if not self.table_dir.is_dir():
            raise MdnexError(self.table_dir, "no such nuScenes table folder (check --dataroot and --version)")
        for t in REQUIRED_TABLES:
            if not (self.table_dir / f"{t}.json").exists():
                raise MdnexError(self.table_dir / f"{t}.json", "missing nuScenes table")
        p = self.table_dir / "scene.json"
        scenes = _load(p)
        for s in scenes:
            _need(s, ("token", "name", "log_token", "first_sample_token"), p)
        if scene_names is not None:
            known = {s["name"] for s in scenes}
            unknown = sorted(set(scene_names) - known)
            if unknown:
                raise MdnexError(p, f"unknown scenes {unknown[:5]}")
            scenes = [s for s in scenes if s["name"] in set(scene_names)]
        self.scenes = scenes
        self.scene_row = {s["token"]: i for i, s in enumerate(scenes)}
        self.scene_by_name = {s["name"]: i for i, s in enumerate(scenes)}
        self.logs = {r["token"]: r for r in _load(self.table_dir / "log.json")}
        self.sensors = {r["token"]: r for r in _load(self.table_dir / "sensor.json")}
        self.calibrated = {r["token"]: r for r in _load(self.table_dir / "calibrated_sensor.json")}
        self.categories = {r["token"]: r["name"] for r in _load(self.table_dir / "category.json")}
        self._load_samples()
        self._load_sample_data()
        self._load_ego_poses()
        self._load_annotations()

    # --- small tables ---------------------------------------------------------------------
    def _load_samples(self) -> None:
        p = self.table_dir / "sample.json"
        tok, ts, sc = [], [], []
        for r in iter_records(p):
            row = self.scene_row.get(r.get("scene_token"))
            if row is None:
                continue
            _need(r, ("token", "timestamp"), p)
            tok.append(r["token"])
            ts.append(int(r["timestamp"]))
            sc.append(row)
        order = np.lexsort((np.asarray(ts, np.int64), np.asarray(sc, np.int32))) if tok else np.zeros(0, int)
        self.sample_token = np.asarray(tok, dtype="S32")[order]
        self.sample_ts = np.asarray(ts, dtype=np.int64)[order]
        self.sample_scene = np.asarray(sc, dtype=np.int32)[order]
        self._sample_lookup = {tok[j]: i for i, j in enumerate(order.tolist())}

    def _channel_of(self, cs_token: str) -> str | None:
        cs = self.calibrated.get(cs_token)
        if cs is None:
            return None
        sensor = self.sensors.get(cs.get("sensor_token"))
        return None if sensor is None else sensor.get("channel")

    def _load_sample_data(self) -> None:
        p = self.table_dir / "sample_data.json"
        wanted = {tok: ch for tok in self.calibrated
                  if (ch := self._channel_of(tok)) in (CAMERA_CHANNEL, POSE_CHANNEL)}
        cols: dict[str, dict[str, list]] = {ch: {k: [] for k in ("token", "scene", "ts", "ego", "cs", "fn", "key", "wh")}
                                            for ch in (CAMERA_CHANNEL, POSE_CHANNEL)}
        for r in iter_records(p):
            ch = wanted.get(r.get("calibrated_sensor_token"))
            if ch is None:
                continue
            i = self._sample_lookup.get(r.get("sample_token"))
            if i is None:
                continue
            _need(r, ("token", "timestamp", "ego_pose_token", "filename"), p)
            c = cols[ch]
            c["token"].append(r["token"])
            c["scene"].append(self.sample_scene[i])
            c["ts"].append(int(r["timestamp"]))
            c["ego"].append(r["ego_pose_token"])
            c["cs"].append(r["calibrated_sensor_token"])
            c["fn"].append(r["filename"])
            c["key"].append(bool(r.get("is_key_frame", False)))
            c["wh"].append((int(r.get("width") or 0), int(r.get("height") or 0)))
        self.sample_data = {}
        for ch, c in cols.items():
            sc, ts = np.asarray(c["scene"], np.int32), np.asarray(c["ts"], np.int64)
            o = np.lexsort((ts, sc))
            self.sample_data[ch] = SampleDataRows(
                token=np.asarray(c["token"], "S32")[o], scene=sc[o], timestamp_us=ts[o],
                ego_pose=np.asarray(c["ego"], "S32")[o], calibrated_sensor=np.asarray(c["cs"], "S32")[o],
                filename=np.asarray(c["fn"], dtype=object)[o], is_key_frame=np.asarray(c["key"], bool)[o],
                size_px=np.asarray(c["wh"], np.int32).reshape(-1, 2)[o])

    def _load_ego_poses(self) -> None:
        p = self.table_dir / "ego_pose.json"
        need = set(self.sample_data[POSE_CHANNEL].ego_pose.tolist()) | set(
            self.sample_data[CAMERA_CHANNEL].ego_pose.tolist())
        need = {t.decode() for t in need}
        tok, ts, pose = [], [], []
        for r in iter_records(p):
            if r.get("token") not in need:
                continue
            _need(r, ("translation", "rotation", "timestamp"), p)
            tok.append(r["token"])
            ts.append(int(r["timestamp"]))
            pose.append(list(r["translation"])[:3] + list(r["rotation"])[:4])
        o = np.argsort(np.asarray(tok, dtype="S32"))
        self.ego_token = np.asarray(tok, dtype="S32")[o]
        self.ego_ts = np.asarray(ts, dtype=np.int64)[o]
        self.ego_pose = np.asarray(pose, dtype=np.float64).reshape(-1, 7)[o]   # x y z qw qx qy qz

    def ego_poses_for(self, tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(timestamps (K,), poses (K, 7)) of ego_pose tokens; unknown tokens are an error."""
        i = np.searchsorted(self.ego_token, tokens)
        i = np.minimum(i, max(len(self.ego_token) - 1, 0))
        if len(tokens) and (len(self.ego_token) == 0 or (self.ego_token[i] != tokens).any()):
            raise MdnexError(self.table_dir / "ego_pose.json", "sample_data refers to a missing ego_pose")
        return self.ego_ts[i], self.ego_pose[i]

    def _load_annotations(self) -> None:
        p = self.table_dir / "sample_annotation.json"
        inst_cat = {}
        for r in iter_records(self.table_dir / "instance.json"):
            inst_cat[r["token"]] = r.get("category_token")
        samp, inst, box = [], [], []
        for r in iter_records(p):
            i = self._sample_lookup.get(r.get("sample_token"))
            if i is None:
                continue
            _need(r, ("instance_token", "translation", "size", "rotation"), p)
            samp.append(i)
            inst.append(r["instance_token"])
            box.append(list(r["translation"])[:3] + list(r["size"])[:3] + list(r["rotation"])[:4])
        samp = np.asarray(samp, dtype=np.int64)
        scene = self.sample_scene[samp] if len(samp) else np.zeros(0, np.int32)
        o = np.lexsort((samp, scene)) if len(samp) else np.zeros(0, int)
        self.ann_sample = samp[o]
        self.ann_scene = scene[o]
        self.ann_instance = np.asarray(inst, dtype="S32")[o]
        self.ann_box = np.asarray(box, dtype=np.float64).reshape(-1, 10)[o]   # xyz, w l h, qwxyz
        self.instance_category = {k: self.categories.get(v, "") for k, v in inst_cat.items()}

    # --- per-scene views -----------------------------------------------------------------------
    def scene(self, name: str) -> dict:
        return self.scenes[self.scene_by_name[name]]

    def scene_samples(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(sample rows, timestamps [us]) of a scene in time order."""
        row = self.scene_by_name[name]
        lo, hi = np.searchsorted(self.sample_scene, [row, row + 1])
        return np.arange(lo, hi), self.sample_ts[lo:hi]

    def scene_annotations(self, name: str):
        """(sample rows (K,), instance tokens (K,), boxes (K, 10)) of a scene."""
        row = self.scene_by_name[name]
        lo, hi = np.searchsorted(self.ann_scene, [row, row + 1])
        return self.ann_sample[lo:hi], self.ann_instance[lo:hi], self.ann_box[lo:hi]

    def location(self, name: str) -> str:
        log = self.logs.get(self.scene(name)["log_token"])
        if log is None:
            raise MdnexError(self.table_dir / "log.json", f"scene {name} refers to a missing log")
        return log.get("location", "")
