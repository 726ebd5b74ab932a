"""Atomic, resumable dataset writer.

Each episode is written into ``episodes/.tmp-<id>-<pid>/`` and renamed into place, so a
crash never leaves a half episode visible. A ledger entry per work item (a scene, a file)
records ``done`` with its episode ids or ``failed`` with a one-line reason; a rerun skips
done items. :meth:`DatasetWriter.finalize` rebuilds ``episodes.parquet`` and ``mdnex.json``
from the per-episode ``meta.json`` files, so it is cheap and idempotent.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mdnex import constants as C
from mdnex import paths
from mdnex.errors import MdnexError
from mdnex.format import schema as S
from mdnex.format.records import EpisodeMeta
from mdnex.io.atomic import fresh_tmp_dir, replace_dir, write_json_atomic
from mdnex.io.fingerprint import episode_fingerprint
from mdnex.io.manifest import build_manifest, check_format_version, write_episodes_table

PARQUET_OPTIONS = dict(compression="zstd", row_group_size=1 << 20)
UNCOMPRESSED_COLUMNS = {"camera": ("jpeg",)}
"""JPEG bytes do not compress further; zstd on them only costs write time."""


def _parquet_options(table_name: str, columns: list[str]) -> dict:
    raw = UNCOMPRESSED_COLUMNS.get(table_name, ())
    if not raw:
        return PARQUET_OPTIONS
    return {**PARQUET_OPTIONS, "compression": {c: ("none" if c in raw else "zstd") for c in columns}}


@dataclass
class EpisodeData:
    """One episode ready to write: meta, tables (``paths.EPISODE_TABLES`` keys) and region raster arrays."""

    meta: EpisodeMeta
    tables: dict
    region: dict | None = None

    def __post_init__(self) -> None:
        unknown = set(self.tables) - set(paths.EPISODE_TABLES)
        if unknown:
            raise ValueError(f"episode {self.meta.episode_id}: unknown tables {sorted(unknown)}")
        if "frames" not in self.tables:
            raise ValueError(f"episode {self.meta.episode_id}: the frames table is required")


def _episode_row(meta: EpisodeMeta, tables: dict[str, pa.Table]) -> dict:
    """The ``episodes`` row: the converter's meta plus statistics derived from the tables."""
    fr = tables["frames"].to_pandas()
    route = tables["route"].to_pandas()
    n = len(fr)
    if n < 2:
        raise ValueError(f"episode {meta.episode_id}: needs at least 2 frames, got {n}")
    speed = fr["speed_mps"].to_numpy(float)
    kappa = np.abs(np.tan(fr["steer_rad"].to_numpy(float)) / meta.vehicle.wheelbase_m)
    yaw = np.unwrap(fr["yaw_rad"].to_numpy(float))
    goal = route.iloc[-1] if len(route) else fr.iloc[-1]
    gx, gy = fr["global_x_m"].to_numpy(float), fr["global_y_m"].to_numpy(float)
    v, o = meta.vehicle, meta.origin
    return {
        "episode_id": meta.episode_id, "source": meta.source, "source_dataset": meta.source_dataset,
        "source_id": meta.source_id, "log_id": meta.log_id, "split": meta.split, "location": meta.location,
        "start_timestamp_us": int(meta.start_timestamp_us), "dt_s": C.DT_S, "n_frames": n,
        "window_start_frame": meta.window_start_frame, "duration_s": (n - 1) * C.DT_S,
        "vehicle_length_m": v.length_m, "vehicle_width_m": v.width_m, "vehicle_height_m": v.height_m,
        "wheelbase_m": v.wheelbase_m, "rear_axle_to_center_m": v.rear_axle_to_center_m,
        "route_length_m": float(route["station_m"].iloc[-1]) if len(route) else 0.0,
        "goal_x_m": float(goal["x_m"]), "goal_y_m": float(goal["y_m"]), "goal_yaw_rad": float(goal["yaw_rad"]),
        "mean_speed_mps": float(np.nanmean(speed)), "max_speed_mps": float(np.nanmax(speed)),
        "mean_abs_curvature_1pm": float(np.nanmean(kappa)), "max_abs_curvature_1pm": float(np.nanmax(kappa)),
        "heading_change_rad": float(yaw[-1] - yaw[0]),
        "tags": sorted(set(meta.tags)),
        "scenario": meta.scenario,
        "has_camera": bool(tables["camera"].num_rows > 0), "has_can": bool(meta.has_can),
        "has_traffic_lights": bool(tables["signals"].num_rows > 0),
        "has_explanations": bool(tables["explanations"].num_rows > 0),
        "origin_x_m": o.x_m, "origin_y_m": o.y_m, "origin_z_m": o.z_m, "origin_yaw_rad": o.yaw_rad,
        "global_min_x_m": float(gx.min()), "global_min_y_m": float(gy.min()),
        "global_max_x_m": float(gx.max()), "global_max_y_m": float(gy.max()),
        "source_files": list(meta.source_files),
        "camera_json": meta.camera.to_json() if meta.camera else None,
        "lineage_json": json.dumps(meta.lineage, sort_keys=True, default=str),
        "fingerprint": "",
    }


def _stats(tables: dict[str, pa.Table]) -> dict:
    agents = tables["agents"]
    layers = Counter(tables["map"].column("layer").to_pylist())
    return {"n_agent_rows": agents.num_rows,
            "n_agent_tracks": len(set(agents.column("track_id").to_pylist())),
            "map_layers": dict(sorted(layers.items()))}


def write_episode(root: Path, data: EpisodeData) -> str:
    """Write one episode atomically. Returns its fingerprint."""
    eid = data.meta.episode_id
    tables = {name: S.conform(data.tables.get(name, S.EPISODE_SCHEMAS[name].empty_table()),
                              S.EPISODE_SCHEMAS[name], f"episode {eid} table {name}")
              for name in paths.EPISODE_TABLES}
    row = _episode_row(data.meta, tables)
    row["fingerprint"] = episode_fingerprint(row, tables, data.region)
    final = paths.episode_dir(root, eid)
    tmp = fresh_tmp_dir(final)
    for name, table in tables.items():
        pq.write_table(table, tmp / f"{name}.parquet", **_parquet_options(name, table.column_names))
    if data.region is not None:
        with open(tmp / paths.REGION_RASTER, "wb") as f:
            np.savez_compressed(f, **data.region)
    with open(tmp / paths.EPISODE_META, "w") as f:
        json.dump({"row": row, "stats": _stats(tables)}, f, indent=1, sort_keys=True, default=str)
    replace_dir(tmp, final)
    return row["fingerprint"]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class DatasetWriter:
    """Writes episodes into ``root`` atomically, with a per-item ledger (create or resume)."""

    def __init__(self, root: str | os.PathLike, command: str, params: dict | None = None):
        """``params``: the conversion parameters (converter, windows, stride, version...). They are
        part of the ledger: a rerun with other parameters is refused instead of mixing episodes."""
        self.root = Path(root)
        self.command = command
        try:
            (self.root / paths.EPISODES_DIR).mkdir(parents=True, exist_ok=True)
            (self.root / paths.LEDGER_DIR).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise MdnexError(self.root, f"cannot create the dataset folder ({e.strerror})") from None
        self._check_existing_version()
        if params is not None:
            self._check_params(params)
        self._remove_stale_temps()

    def _check_params(self, params: dict) -> None:
        p = self.root / paths.LEDGER_DIR / PARAMS_FILE
        want = json.loads(json.dumps(params, sort_keys=True, default=str))
        if p.exists():
            try:
                have = json.loads(p.read_text())
            except (OSError, ValueError):
                raise MdnexError(p, "unreadable conversion parameters") from None
            if have != want:
                diff = ", ".join(f"{k}={have.get(k)!r} (now {want.get(k)!r})" for k in sorted(set(have) | set(want))
                                 if have.get(k) != want.get(k))
                raise MdnexError(self.root, f"was converted with other parameters: {diff}; "
                                            "convert into another --out")
        elif any(self.root.joinpath(paths.LEDGER_DIR).glob("*.json")):
            raise MdnexError(self.root, "holds a conversion without recorded parameters; convert into another --out")
        else:
            write_json_atomic(p, want)

    @contextlib.contextmanager
    def exclusive(self):
        """Hold the folder's advisory lock while converting: a second writer says who holds it and stops."""
        lock = self.root / paths.LEDGER_DIR / LOCK_FILE
        f = open(lock, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise MdnexError(self.root, f"is being written by {holder}; wait for it or convert into another --out") \
                from None
        try:
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()} ({self.command})")
            f.flush()
            yield self
        finally:
            f.close()

    def _check_existing_version(self) -> None:
        mf = self.root / paths.MANIFEST
        if mf.exists():
            check_format_version(json.loads(mf.read_text()).get("format_version", "0"), mf)

    def _remove_stale_temps(self) -> None:
        for p in (self.root / paths.EPISODES_DIR).glob(paths.TMP_PREFIX + "*"):
            pid = p.name.rsplit("-", 1)[-1]
            if not (pid.isdigit() and _pid_alive(int(pid)) and int(pid) != os.getpid()):
                shutil.rmtree(p, ignore_errors=True)

    # --- ledger ---------------------------------------------------------------------
    def _ledger(self, item_id: str) -> dict | None:
        p = paths.ledger_path(self.root, _ledger_key(item_id))
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            return None

    def is_done(self, item_id: str) -> bool:
        entry = self._ledger(item_id)
        if not entry or entry.get("status") != "done":
            return False
        return all((paths.episode_dir(self.root, e) / paths.EPISODE_META).exists() for e in entry["episodes"])

    def write_item(self, item_id: str, episodes: list[EpisodeData]) -> list[str]:
        """Write every episode of a work item, then mark the item done. Returns episode ids."""
        old = self._ledger(item_id) or {}
        ids = []
        for ep in episodes:
            write_episode(self.root, ep)
            ids.append(ep.meta.episode_id)
        for stale in set(old.get("episodes", [])) - set(ids):
            shutil.rmtree(paths.episode_dir(self.root, stale), ignore_errors=True)
        write_json_atomic(paths.ledger_path(self.root, _ledger_key(item_id)),
                          {"item": item_id, "status": "done", "episodes": ids})
        return ids

    def record_failure(self, item_id: str, message: str) -> None:
        write_json_atomic(paths.ledger_path(self.root, _ledger_key(item_id)),
                          {"item": item_id, "status": "failed", "error": " ".join(str(message).split()),
                           "episodes": []})

    def failures(self) -> dict[str, str]:
        out = {}
        for p in sorted((self.root / paths.LEDGER_DIR).glob("*.json")):
            entry = json.loads(p.read_text())
            if entry.get("status") == "failed":
                out[entry["item"]] = entry.get("error", "")
        return out

    def finalize(self, links: dict[str, str] | None = None, extra: dict | None = None) -> dict:
        """Rebuild ``episodes.parquet`` and ``mdnex.json`` from the episodes on disk.

        The data card is not the writer's job: the converters and the subset builder write it
        afterwards (:func:`mdnex.subset.card.write_data_card`)."""
        metas = load_episode_metas(self.root, links)
        write_episodes_table(self.root, [m["row"] for m in metas])
        manifest = build_manifest(metas, self.command, links=links, failed=len(self.failures()), extra=extra)
        write_json_atomic(self.root / paths.MANIFEST, manifest)
        return manifest


PARAMS_FILE = "conversion-parameters"
"""In the ledger folder (JSON, kept apart from the ``*.json`` item entries): the conversion
parameters every item of the dataset was converted with."""
LOCK_FILE = ".lock"
"""In the ledger folder: the advisory lock of the process converting into the dataset."""


def _ledger_key(item_id: str) -> str:
    """A file-name-safe ledger key for any item id (paths, globs)."""
    safe = re.sub(r"[^A-Za-z0-9_.\-]", "_", item_id)[-80:].lstrip("._-") or "item"
    return f"{safe}-{hashlib.sha1(item_id.encode()).hexdigest()[:10]}"


def load_episode_metas(root: Path, links: dict[str, str] | None = None) -> list[dict]:
    """The ``meta.json`` of every visible episode, sorted by episode id (own and linked)."""
    root = Path(root)
    found = {}
    for p in (root / paths.EPISODES_DIR).glob(f"*/{paths.EPISODE_META}"):
        if not p.parent.name.startswith(paths.TMP_PREFIX):
            found[p.parent.name] = p
    for eid, src in (links or {}).items():
        src_root = (root / src) if not os.path.isabs(src) else Path(src)
        found[eid] = paths.episode_dir(src_root, eid) / paths.EPISODE_META
    out = []
    for eid in sorted(found):
        try:
            out.append(json.loads(found[eid].read_text()))
        except (OSError, ValueError) as e:
            raise MdnexError(found[eid], f"unreadable episode meta ({e})") from None
    return out


__all__ = ["DatasetWriter", "EpisodeData", "write_episode", "load_episode_metas"]
