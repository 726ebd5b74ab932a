"""A small test world for the evaluator: roads built with the real assembler, split ``test``.

Three 20 s logs (straight, left curve, right curve) cut into 8 s windows every 4 s:
9 episodes with drivable area, lanes, region rasters and BEV crops. Importable by the
other evaluator tests (``from test_eval_world import world_ds``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import shapely

from mdnex import constants as C
from mdnex.converters.assemble import SourceLog, assemble_episodes
from mdnex.format.records import VehicleSpec
from mdnex.io.writer import DatasetWriter

N_FRAMES = 200


def _track(kind: str, speed_mps: float, x0: float, y0: float, yaw0: float):
    s = np.arange(N_FRAMES) * speed_mps * C.DT_S
    straight, r = 40.0, 30.0
    sign = {"straight": 0.0, "left": 1.0, "right": -1.0}[kind]
    arc = np.maximum(s - straight, 0.0)
    if sign == 0.0:
        xl, yl, yawl = s, np.zeros_like(s), np.zeros_like(s)
    else:
        xl = np.where(s < straight, s, straight + r * np.sin(arc / r))
        yl = sign * np.where(s < straight, 0.0, r * (1 - np.cos(arc / r)))
        yawl = sign * arc / r
    c, sn = np.cos(yaw0), np.sin(yaw0)
    return x0 + c * xl - sn * yl, y0 + sn * xl + c * yl, yawl + yaw0


def make_log(kind: str, k: int, split: str = "test") -> SourceLog:
    x, y, yaw = _track(kind, 7.0 + 0.5 * k, 500.0 * k, 100.0, 0.2 * k)
    ts = 1_700_000_000_000_000 + k * 10**9 + np.arange(N_FRAMES, dtype=np.int64) * 100_000
    # extend the road 30 m beyond both ends so tracking past the goal stays on the map
    ext = 30.0
    px = np.concatenate([[x[0] - ext * np.cos(yaw[0])], x, [x[-1] + ext * np.cos(yaw[-1])]])
    py = np.concatenate([[y[0] - ext * np.sin(yaw[0])], y, [y[-1] + ext * np.sin(yaw[-1])]])
    centre = shapely.LineString(np.c_[px, py])
    elements = pd.DataFrame({
        "element_id": [f"da-{k}", f"lane-{k}", f"lp-{k}"],
        "layer": ["drivable_area", "lane_centerline", "lane_polygon"],
        "source_id": [f"da-{k}", f"lane-{k}", f"lp-{k}"],
        "geometry": [centre.buffer(5.0), centre, centre.buffer(1.75)],
        "speed_limit_mps": [np.nan, 13.9, np.nan],
    })
    return SourceLog(source="nuscenes", source_dataset="test-world", source_id=f"{kind}-{k}",
                     log_id=f"log-{kind}-{k}", location="testtown", timestamps_us=ts,
                     ego_global=np.c_[x, y, np.zeros(N_FRAMES), yaw], vehicle=VehicleSpec(), split=split,
                     map_elements=elements, tags=("day", kind), lineage={"labels": "inverse-rollout-model"})


def write_world(root: Path, kinds=("straight", "left", "right"), window_s: float = 8.0,
                stride_s: float = 4.0) -> Path:
    w = DatasetWriter(root, command="test-world")
    for k, kind in enumerate(kinds):
        w.write_item(f"{kind}-{k}", assemble_episodes(make_log(kind, k), window_s=window_s, stride_s=stride_s))
    w.finalize()
    return root


@pytest.fixture(scope="session")
def world_ds(tmp_path_factory) -> Path:
    return write_world(tmp_path_factory.mktemp("world") / "ds")


def test_world_has_test_episodes(world_ds):
    import mdnex

    ds = mdnex.open_dataset(world_ds)
    assert len(ds.episode_ids("test")) == 9
    ep = ds.episode(ds.episode_ids("test")[0])
    assert ep.region() is not None and ep.bev([0]).shape == (1, len(C.BEV_LAYERS), 256, 256)
