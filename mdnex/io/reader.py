"""Lazy reader of an MD-NEX dataset: the episodes table up front, per-episode tables on demand.

Column projection is passed down to Parquet, so a loader reads only the columns and
blobs it asks for. Linked subsets (manifest ``links``) resolve episodes in their source
datasets transparently.
"""

from __future__ import annotations

import json
import os
import zipfile
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mdnex import paths
from mdnex.errors import MdnexError
from mdnex.format import schema as S
from mdnex.format.bev import decode_bev
from mdnex.format.records import CameraCalibration, GlobalOrigin, VehicleSpec
from mdnex.io.manifest import read_manifest

# shapely (map geometry) and cv2 (camera decoding) load inside the readers that need them, so
# ``open_dataset`` stays light for callers that only read tables.


def read_table(path: Path, schema: pa.Schema, columns: list[str] | None = None,
               added: dict | None = None) -> pa.Table:
    """Read a Parquet table, checking the schema; any failure is a one-line MdnexError naming the file.

    ``added``: columns a later minor format version introduced -> the value older files mean.
    """
    if not path.exists():
        raise MdnexError(path, "missing file")
    added = added or {}
    try:
        pf = pq.ParquetFile(path)
        found = pf.schema_arrow
        missing = [f.name for f in schema if f.name not in found.names and f.name in added]
        for field in schema:
            if field.name in missing:
                continue
            if field.name not in found.names:
                raise MdnexError(path, f"schema mismatch: column {field.name!r} missing")
            if found.field(field.name).type != field.type:
                raise MdnexError(path, f"schema mismatch: column {field.name!r} is {found.field(field.name).type}, "
                                       f"expected {field.type}")
        table = pf.read(columns=[c for c in columns if c not in missing] if columns is not None else None)
        for name in missing:
            if columns is None or name in columns:
                table = table.append_column(schema.field(name), pa.array([added[name]] * table.num_rows,
                                                                          schema.field(name).type))
        return table
    except MdnexError:
        raise
    except (OSError, pa.ArrowException) as e:
        raise MdnexError(path, f"unreadable Parquet ({str(e).splitlines()[0]})") from None


class Episode:
    """One episode: the ``episodes`` row plus lazy access to its tables and blobs."""

    def __init__(self, root: Path, row: dict):
        self.root = Path(root)
        self.meta = row
        self.episode_id = row["episode_id"]
        self.dir = paths.episode_dir(self.root, self.episode_id)

    def __repr__(self) -> str:
        return f"Episode({self.episode_id!r}, {self.meta['n_frames']} frames)"

    # --- typed views of the row ---------------------------------------------------------
    @property
    def vehicle(self) -> VehicleSpec:
        m = self.meta
        return VehicleSpec(m["vehicle_length_m"], m["vehicle_width_m"], m["vehicle_height_m"],
                           m["wheelbase_m"], m["rear_axle_to_center_m"])

    @property
    def origin(self) -> GlobalOrigin:
        m = self.meta
        return GlobalOrigin(m["origin_x_m"], m["origin_y_m"], m["origin_z_m"], m["origin_yaw_rad"])

    @property
    def camera_calibration(self) -> CameraCalibration | None:
        text = self.meta.get("camera_json")
        return CameraCalibration.from_json(text if isinstance(text, str) else None)  # NaN: no camera

    @property
    def lineage(self) -> dict:
        return json.loads(self.meta.get("lineage_json") or "{}")

    # --- tables ------------------------------------------------------------------------------
    def table(self, name: str, columns: list[str] | None = None) -> pa.Table:
        return read_table(paths.table_path(self.root, self.episode_id, name), S.EPISODE_SCHEMAS[name], columns)

    def frames(self, columns: list[str] | None = None) -> pd.DataFrame:
        return self.table("frames", columns).to_pandas()

    def agents(self, columns: list[str] | None = None) -> pd.DataFrame:
        return self.table("agents", columns).to_pandas()

    def map(self, columns: list[str] | None = None) -> pd.DataFrame:
        return self.table("map", columns).to_pandas()

    def map_geometries(self, layers: tuple[str, ...] | None = None) -> pd.DataFrame:
        """The map table with a decoded shapely ``geometry`` column (episode-local metres)."""
        import shapely

        df = self.map()
        if layers is not None:
            df = df[df["layer"].isin(layers)].reset_index(drop=True)
        df["geometry"] = shapely.from_wkb(df["geometry_wkb"].to_numpy())
        return df

    def signals(self) -> pd.DataFrame:
        return self.table("signals").to_pandas()

    def route(self) -> pd.DataFrame:
        return self.table("route").to_pandas()

    def explanations(self) -> pd.DataFrame:
        return self.table("explanations").to_pandas()

    # --- blobs ------------------------------------------------------------------------------
    def camera_jpeg(self, frame_indices=None) -> dict[int, bytes]:
        """JPEG bytes per frame index (only frames that have an image)."""
        t = self.table("camera", ["frame_index", "jpeg"])
        idx = t.column("frame_index").to_numpy()
        keep = np.arange(len(idx)) if frame_indices is None else np.nonzero(np.isin(idx, frame_indices))[0]
        jpeg = t.column("jpeg")
        return {int(idx[i]): jpeg[int(i)].as_py() for i in keep}

    def camera_image(self, frame_index: int) -> np.ndarray | None:
        """Decoded BGR image (H, W, 3) uint8 of a frame, or None when it has no image."""
        import cv2

        blob = self.camera_jpeg([frame_index]).get(int(frame_index))
        if blob is None:
            return None
        img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise MdnexError(f"episode {self.episode_id} frame {frame_index}", "camera JPEG does not decode")
        return img

    def bev_blobs(self, frame_indices=None) -> tuple[np.ndarray, list[bytes]]:
        t = self.table("bev")
        idx = t.column("frame_index").to_numpy()
        keep = np.arange(len(idx)) if frame_indices is None else np.nonzero(np.isin(idx, frame_indices))[0]
        col = t.column("bev")
        return idx[keep], [col[int(i)].as_py() for i in keep]

    def bev(self, frame_indices=None) -> np.ndarray:
        """Stored BEV crops at the logged pose, (N, C, 256, 256) uint8 in {0, 1}."""
        idx, blobs = self.bev_blobs(frame_indices)
        try:
            return np.stack([decode_bev(b) for b in blobs]) if blobs else np.zeros((0, 0, 0, 0), np.uint8)
        except ValueError as e:
            raise MdnexError(paths.table_path(self.root, self.episode_id, "bev"), str(e)) from None

    def region(self) -> dict[str, np.ndarray] | None:
        """Region raster arrays (see ``mdnex.raster.region.RegionRaster.from_arrays``), or None."""
        p = self.dir / paths.REGION_RASTER
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise MdnexError(p, f"unreadable region raster ({e})") from None


class Dataset:
    """An MD-NEX dataset folder (``mdnex.open_dataset``)."""

    def __init__(self, path: str | os.PathLike):
        self.root = Path(path)
        if not self.root.is_dir():
            raise MdnexError(self.root, "no such dataset folder")
        self.manifest = read_manifest(self.root)
        self.links: dict[str, str] = self.manifest.get("links", {})

    @property
    def fingerprint(self) -> str:
        return self.manifest["fingerprint"]

    @cached_property
    def episodes(self) -> pd.DataFrame:
        df = read_table(self.root / paths.EPISODES_TABLE, S.EPISODES, added=S.EPISODES_ADDED).to_pandas()
        for eid in df["episode_id"]:
            try:  # an id is a folder name: a tampered one (``../x``) must not reach the file system
                paths.check_id(str(eid))
            except ValueError as e:
                raise MdnexError(self.root / paths.EPISODES_TABLE, str(e)) from None
        return df

    def __len__(self) -> int:
        return len(self.episodes)

    def episode_ids(self, split: str | None = None) -> list[str]:
        df = self.episodes
        if split is not None:
            df = df[df["split"] == split]
        return df["episode_id"].tolist()

    def episode_root(self, episode_id: str) -> Path:
        src = self.links.get(episode_id)
        if src is None:
            return self.root
        return Path(src) if os.path.isabs(src) else (self.root / src)

    def episode(self, episode_id: str) -> Episode:
        rows = self.episodes[self.episodes["episode_id"] == episode_id]
        if rows.empty:
            raise MdnexError(self.root, f"unknown episode {episode_id!r}")
        return Episode(self.episode_root(episode_id), rows.iloc[0].to_dict())

    def __iter__(self):
        for row in self.episodes.to_dict("records"):
            yield Episode(self.episode_root(row["episode_id"]), row)
