"""A small closed-loop-ready dataset built through the real assembler and writer.

Straight and gently curving two-lane roads (drivable area, centreline, edges), a 10 Hz ego
track, a parked car beside the road and camera frames; whole logs go to train or test.
Used by the ablate tests; its own test checks the dataset reads back with a region raster.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import shapely

from mdnex.converters.assemble import SourceLog, assemble_episodes
from mdnex.format.records import CameraCalibration, VehicleSpec
from mdnex.io.writer import DatasetWriter


def _log(i: int, split: str, n: int = 100) -> SourceLog:
    speed = 5.0 + i
    s = np.arange(n) * speed * 0.1
    curv = 0.004 * (1 if i % 2 else -1)
    yaw = 0.2 * i + curv * s
    x = 500.0 * i + np.cumsum(np.r_[0.0, np.cos(yaw[:-1]) * np.diff(s)])
    y = 100.0 + np.cumsum(np.r_[0.0, np.sin(yaw[:-1]) * np.diff(s)])
    ts = 1_700_000_000_000_000 + i * 10**9 + np.arange(n, dtype=np.int64) * 100_000
    centre = shapely.LineString(np.c_[x, y])
    ext = shapely.LineString(np.c_[x + 40 * np.cos(yaw[-1]) * np.r_[np.zeros(n - 1), 1],
                                   y + 40 * np.sin(yaw[-1]) * np.r_[np.zeros(n - 1), 1]])
    road = shapely.union(centre, ext).buffer(4.0)
    edges = road.exterior
    maps = pd.DataFrame({"element_id": [f"da{i}", f"lane{i}", f"edge{i}"],
                         "layer": ["drivable_area", "lane_centerline", "road_edge"],
                         "source_id": [f"da{i}", f"lane{i}", f"edge{i}"],
                         "geometry": [road, centre, edges], "speed_limit_mps": [None, 13.9, None]})
    k = n // 2
    park = pd.DataFrame({"frame_index": np.arange(n), "track_id": "parked", "agent_class": "vehicle",
                         "source_class": "vehicle.car", "x_m": x[k] - 6.5 * np.sin(yaw[k]),
                         "y_m": y[k] + 6.5 * np.cos(yaw[k]), "z_m": 0.0, "yaw_rad": yaw[k], "length_m": 4.5,
                         "width_m": 1.9, "height_m": 1.6, "vx_mps": 0.0, "vy_mps": 0.0, "valid": True,
                         "interpolated": False})
    img = np.full((90, 160, 3), 90, np.uint8)
    cv2.rectangle(img, (0, 50), (159, 89), (60, 60, 60), -1)
    jpeg = cv2.imencode(".jpg", img)[1].tobytes()
    cam = pd.DataFrame({"frame_index": np.arange(0, n, 5), "timestamp_us": ts[::5],
                        "source_file": "samples/CAM_FRONT/f.jpg", "jpeg": [jpeg] * len(ts[::5])})
    cal = CameraCalibration("CAM_FRONT", 100.0, 100.0, 80.0, 45.0, 160, 90, tuple(np.eye(4).ravel()))
    return SourceLog(source="nuscenes", source_dataset="v1.0-test", source_id=f"scene-{i:04d}",
                     log_id=f"log-{i}", location="testtown", timestamps_us=ts,
                     ego_global=np.c_[x, y, np.zeros(n), yaw], vehicle=VehicleSpec(), split=split,
                     agents=park, map_elements=maps, camera=cam, camera_calibration=cal,
                     tags=("day",), source_files=("generated",), lineage={"labels": "inverse-rollout-model"})


def write_drivable_dataset(root: Path, n_logs: int = 4, n_test: int = 2) -> Path:
    """Logs 0..n_test-1 -> test, the rest -> train; 6 s windows every 3 s."""
    w = DatasetWriter(root, command="test")
    for i in range(n_logs):
        log = _log(i, "test" if i < n_test else "train")
        w.write_item(log.source_id, assemble_episodes(log, window_s=6.0, stride_s=3.0))
    w.finalize()
    return root


def test_drivable_dataset(tmp_path):
    from mdnex.io.reader import Dataset

    ds = Dataset(write_drivable_dataset(tmp_path / "ds"))
    assert set(ds.episodes["split"]) == {"train", "test"}
    ep = ds.episode(ds.episode_ids("test")[0])
    assert ep.region() is not None and len(ep.frames()) == 61 and ep.camera_jpeg()
