"""Small real datasets (written by DatasetWriter) shared by the subset tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mdnex.converters.common import finalize_dataset
from mdnex.format.records import EpisodeMeta
from mdnex.io.writer import DatasetWriter, EpisodeData
from mdnex.metrics.rules import load_rules
from mdnex.sim.labels import build_ego_frames, origin_of

LOCATIONS = {"nuscenes": ("boston-seaport", "singapore-onenorth"), "waymo": ("location_sf", "location_phx"),
             "bddx": ("berkeley",)}


def tiny_episode(eid: str, source: str, log_id: str, location: str, x0_m: float, y0_m: float,
                 speed_mps: float = 5.0, yaw_rate_radps: float = 0.0, n: int = 30, tags=(),
                 has_can: bool = False, window_start_frame: int = 0) -> EpisodeData:
    """A constant-speed, constant-yaw-rate episode of ``n`` frames starting at (x0_m, y0_m) global."""
    t = np.arange(n) * 0.1
    yaw = 0.3 + yaw_rate_radps * t
    if abs(yaw_rate_radps) > 1e-9:
        r = speed_mps / yaw_rate_radps
        gx = x0_m + r * (np.sin(yaw) - np.sin(yaw[0]))
        gy = y0_m - r * (np.cos(yaw) - np.cos(yaw[0]))
    else:
        gx = x0_m + speed_mps * t * np.cos(yaw)
        gy = y0_m + speed_mps * t * np.sin(yaw)
    gz = np.zeros(n)
    origin = origin_of(gx, gy, gz, yaw)
    ts = (1_600_000_000_000_000 + np.arange(n) * 100_000).astype(np.int64)
    frames, route = build_ego_frames(ts, gx, gy, gz, yaw, origin, 2.588, load_rules().rollout)
    meta = EpisodeMeta(episode_id=eid, source=source, source_dataset=f"{source}-test", source_id=log_id,
                       log_id=log_id, location=location, start_timestamp_us=int(ts[0]), origin=origin,
                       tags=tuple(tags), has_can=has_can, window_start_frame=window_start_frame,
                       lineage={"labels": "inverse-rollout-model", "converter": "test"})
    agents = pd.DataFrame({
        "frame_index": np.arange(n, dtype=np.int32), "track_id": ["a1"] * n,
        "agent_class": ["vehicle"] * n, "source_class": [f"{source}.car"] * n,
        "x_m": np.full(n, 10.0), "y_m": np.zeros(n), "z_m": np.zeros(n), "yaw_rad": np.zeros(n),
        "length_m": np.full(n, 4.5), "width_m": np.full(n, 1.9), "height_m": np.full(n, 1.5),
        "vx_mps": np.zeros(n), "vy_mps": np.zeros(n), "valid": np.ones(n, bool),
        "interpolated": np.arange(n) % 5 != 0,
    })
    return EpisodeData(meta=meta, tables={"frames": frames, "route": route, "agents": agents})


def make_dataset(root: Path, n_logs: dict[str, int], windows_per_log: int = 2, seed: int = 0,
                 prefix: str = "") -> Path:
    """A dataset with ``n_logs[source]`` logs per source, ``windows_per_log`` episodes each.

    Logs of one source are spaced 500 m apart (no shared ground); windows of a log overlap.
    """
    rng = np.random.default_rng(seed)
    w = DatasetWriter(root, command="test make_dataset")
    for source, nl in n_logs.items():
        for li in range(nl):
            log = f"{prefix}{source}-log{li:03d}"
            loc = LOCATIONS[source][li % len(LOCATIONS[source])]
            eps = []
            for k in range(windows_per_log):
                tags = [t for t, p in (("rain", 0.3), ("night", 0.3)) if rng.random() < p]
                eps.append(tiny_episode(f"{log}-w{k}", source, log, loc, 500.0 * li + 3.0 * k, 100.0,
                                        speed_mps=float(rng.uniform(1, 12)),
                                        yaw_rate_radps=float(rng.uniform(-0.2, 0.2)), tags=tags,
                                        has_can=source == "nuscenes" and li % 2 == 0, window_start_frame=10 * k))
            w.write_item(log, eps)
    finalize_dataset(w)
    return Path(root)


def test_helper_dataset_is_valid(tmp_path):
    import mdnex
    from mdnex.io.validate import validate_dataset

    root = make_dataset(tmp_path / "ds", {"nuscenes": 2, "waymo": 1}, windows_per_log=2)
    assert validate_dataset(root) == []
    ds = mdnex.open_dataset(root)
    assert len(ds.episodes) == 6
    assert set(ds.episodes["source"]) == {"nuscenes", "waymo"}
    assert (root / "README.md").exists()
