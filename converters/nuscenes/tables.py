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

from mdnex.converters.nuscenes.jsonstream import iter_records
from mdnex.errors import MdnexError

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


class _Columns:
    """Rows appended as tuples become numpy columns every ``chunk`` rows, so a table of
    millions of records never lives as Python objects. ``spec``: name -> (dtype, width or None)."""

    def __init__(self, spec: dict[str, tuple], chunk: int = 8192, keep=None):
        self.spec, self.chunk, self.keep = spec, chunk, keep
        self.rows: list[tuple] = []
        self.parts: dict[str, list[np.ndarray]] = {n: [] for n in spec}

    def add(self, *values) -> None:
        self.rows.append(values)
        if len(self.rows) >= self.chunk:
            self._flush()

    def _flush(self) -> None:
        if self.rows:
            chunk = {}
            for (name, (dtype, width)), col in zip(self.spec.items(), zip(*self.rows)):
                a = np.asarray(col, dtype=dtype)
                chunk[name] = a.reshape(-1, width) if width else a
            mask = self.keep(chunk) if self.keep is not None else None
            for name, a in chunk.items():
                self.parts[name].append(a if mask is None else a[mask])
            self.rows = []

    def arrays(self) -> dict[str, np.ndarray]:
        self._flush()
        out = {}
        for name, (dtype, width) in self.spec.items():
            empty = np.zeros((0, width) if width else (0,), dtype=dtype)
            out[name] = np.concatenate(self.parts[name]) if self.parts[name] else empty
        return out


def _member(values: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    """``np.isin(values, sorted_keys)`` for a sorted key array, by binary search."""
    if not len(sorted_keys):
        return np.zeros(len(values), bool)
    i = np.minimum(np.searchsorted(sorted_keys, values), len(sorted_keys) - 1)
    return sorted_keys[i] == values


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
    filename: np.ndarray        # (K,) bytes (S), relative to the dataroot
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
        self._broken: dict[int, str] = {}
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
        spec = {"token": ("S32", None), "scene": (np.int32, None), "ts": (np.int64, None), "ego": ("S32", None),
                "cs": ("S32", None), "fn": ("S", None), "key": (bool, None), "wh": (np.int32, 2)}
        cols = {ch: _Columns(spec) for ch in (CAMERA_CHANNEL, POSE_CHANNEL)}
        for r in iter_records(p):
            ch = wanted.get(r.get("calibrated_sensor_token"))
            if ch is None:
                continue
            i = self._sample_lookup.get(r.get("sample_token"))
            if i is None:
                continue
            if not self._usable(r, ("token", "timestamp", "ego_pose_token", "filename"), p, self.sample_scene[i]):
                continue
            cols[ch].add(r["token"], self.sample_scene[i], int(r["timestamp"]), r["ego_pose_token"],
                         r["calibrated_sensor_token"], str(r["filename"]).encode(), bool(r.get("is_key_frame", False)),
                         (int(r.get("width") or 0), int(r.get("height") or 0)))
        self.sample_data = {}
        for ch, cc in cols.items():
            c = cc.arrays()
            o = np.lexsort((c["ts"], c["scene"]))
            self.sample_data[ch] = SampleDataRows(
                token=c["token"][o], scene=c["scene"][o], timestamp_us=c["ts"][o], ego_pose=c["ego"][o],
                calibrated_sensor=c["cs"][o], filename=c["fn"][o], is_key_frame=c["key"][o], size_px=c["wh"][o])

    def _load_ego_poses(self) -> None:
        p = self.table_dir / "ego_pose.json"
        need = np.unique(np.concatenate([self.sample_data[POSE_CHANNEL].ego_pose,
                                         self.sample_data[CAMERA_CHANNEL].ego_pose]))
        # membership is tested per chunk by binary search in the sorted token array: no set of 2.6 M
        # strings, and no np.isin, which sorts `need` again for every chunk (O(N^2) at trainval size)
        cols = _Columns({"token": ("S32", None), "ts": (np.int64, None), "pose": (np.float64, 7)},
                        keep=lambda c: _member(c["token"], need))
        for r in iter_records(p):
            try:
                _need(r, ("token", "translation", "rotation", "timestamp"), p)
                pose = [float(v) for v in list(r["translation"])[:3] + list(r["rotation"])[:4]]
                ok = len(pose) == 7
            except (MdnexError, TypeError, ValueError):
                ok = False
            if ok:
                cols.add(r["token"], int(r["timestamp"]), pose)
            # a malformed pose is left out: only the scenes that use it fail ("missing ego_pose")
        c = cols.arrays()
        o = np.argsort(c["token"])
        self.ego_token, self.ego_ts = c["token"][o], c["ts"][o]
        self.ego_pose = c["pose"][o]   # x y z qw qx qy qz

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
        cols = _Columns({"sample": (np.int64, None), "inst": ("S32", None), "box": (np.float64, 10)})
        for r in iter_records(p):
            i = self._sample_lookup.get(r.get("sample_token"))
            if i is None:
                continue
            if not self._usable(r, ("instance_token", "translation", "size", "rotation"), p, self.sample_scene[i]):
                continue
            box = list(r["translation"])[:3] + list(r["size"])[:3] + list(r["rotation"])[:4]
            if len(box) != 10 or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in box):
                self._broken.setdefault(int(self.sample_scene[i]),
                                        f"{p}: annotation {r.get('token', '?')} has a malformed box")
                continue
            cols.add(i, r["instance_token"], box)
        c = cols.arrays()
        samp, inst, box = c["sample"], c["inst"], c["box"]
        scene = self.sample_scene[samp] if len(samp) else np.zeros(0, np.int32)
        o = np.lexsort((samp, scene)) if len(samp) else np.zeros(0, int)
        self.ann_sample = samp[o]
        self.ann_scene = scene[o]
        self.ann_instance = np.asarray(inst, dtype="S32")[o]
        self.ann_box = np.asarray(box, dtype=np.float64).reshape(-1, 10)[o]   # xyz, w l h, qwxyz
        self.instance_category = {k: self.categories.get(v, "") for k, v in inst_cat.items()}

    def _usable(self, rec: dict, keys: tuple[str, ...], path: Path, scene_row) -> bool:
        """Whether a record has its fields; a bad record marks only its own scene broken."""
        missing = [k for k in keys if k not in rec]
        if missing:
            self._broken.setdefault(int(scene_row), f"{path}: record {rec.get('token', '?')} lacks {missing}")
        return not missing

    def check_scene(self, name: str) -> None:
        """Raise the first table error recorded for this scene, if any."""
        msg = self._broken.get(self.scene_by_name[name])
        if msg:
            raise MdnexError(f"nuscenes {self.version} {name}", msg)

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
