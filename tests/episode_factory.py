"""Small, fully-formed episodes for tests: a straight-then-curving road, a lead car, camera and BEV blobs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import shapely

from mdnex import constants as C
from mdnex.format.bev import encode_bev
from mdnex.format.records import CameraCalibration, EpisodeMeta, VehicleSpec
from mdnex.io.writer import DatasetWriter, EpisodeData
from mdnex.metrics.rules import load_rules
from mdnex.sim.labels import build_ego_frames, origin_of


def ego_track(n: int = 200, speed_mps: float = 8.0, radius_m: float = 30.0, x0: float = 100.0,
              y0: float = 200.0, yaw0: float = 0.3):
    """Global rear-axle track: straight for 40 m then a left arc. Returns (t_us, x, y, z, yaw)."""
    s = np.arange(n) * speed_mps * C.DT_S
    straight = 40.0
    xl = np.where(s < straight, s, straight + radius_m * np.sin((s - straight) / radius_m))
    yl = np.where(s < straight, 0.0, radius_m * (1 - np.cos((s - straight) / radius_m)))
    yawl = np.where(s < straight, 0.0, (s - straight) / radius_m)
    c, sn = np.cos(yaw0), np.sin(yaw0)
    x, y = x0 + c * xl - sn * yl, y0 + sn * xl + c * yl
    t = 1_600_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000
    return t, x, y, np.zeros(n), yawl + yaw0


def make_episode(episode_id: str = "ep-0000", n: int = 200, seed: int = 0, camera: bool = True) -> EpisodeData:
    rng = np.random.default_rng(seed)
    t, gx, gy, gz, gyaw = ego_track(n, speed_mps=6.0 + seed)
    vehicle = VehicleSpec()
    origin = origin_of(gx, gy, gz, gyaw)
    frames, route = build_ego_frames(t, gx, gy, gz, gyaw, origin, vehicle.wheelbase_m, load_rules().rollout)
    frames["has_image"] = camera
    frames["image_offset_us"] = 0 if camera else None
    # a lead vehicle 15 m ahead along the same path
    lead = frames[["frame_index", "x_m", "y_m", "yaw_rad"]].copy()
    shift = 15
    lead[["x_m", "y_m", "yaw_rad"]] = np.vstack([lead[["x_m", "y_m", "yaw_rad"]].to_numpy()[shift:],
                                                 np.repeat(lead[["x_m", "y_m", "yaw_rad"]].to_numpy()[-1:], shift, 0)])
    agents = lead.assign(track_id="lead", agent_class="vehicle", source_class="vehicle.car", z_m=0.0,
                         length_m=4.5, width_m=1.9, height_m=1.6, vx_mps=0.0, vy_mps=0.0, valid=True,
                         interpolated=False)
    road = shapely.LineString(np.c_[frames["x_m"], frames["y_m"]]).buffer(6.0)
    lane = shapely.LineString(np.c_[frames["x_m"], frames["y_m"]])
    map_df = pd.DataFrame({
        "element_id": ["da-0", "lane-0"], "layer": ["drivable_area", "lane_centerline"],
        "source_id": ["da-0", "lane-0"], "geometry_wkb": [shapely.to_wkb(road), shapely.to_wkb(lane)],
        "speed_limit_mps": [None, 13.9], "lane_type": [None, "surface_street"],
    })
    tables = {"frames": frames, "route": route, "agents": agents, "map": map_df}
    if camera:
        img = np.full((90, 160, 3), 40 + 10 * seed, np.uint8)
        cv2.line(img, (80, 89), (80, 45), (255, 255, 255), 2)
        jpeg = cv2.imencode(".jpg", img)[1].tobytes()
        tables["camera"] = pd.DataFrame({"frame_index": frames["frame_index"], "timestamp_us": frames["timestamp_us"],
                                         "source_file": "samples/CAM_FRONT/x.jpg", "jpeg": [jpeg] * n})
    layers = np.zeros((len(C.BEV_LAYERS), 256, 256), np.uint8)
    layers[0, 64:192, 100:156] = 1
    tables["bev"] = pd.DataFrame({"frame_index": frames["frame_index"], "bev": [encode_bev(layers)] * n})
    cal = CameraCalibration("CAM_FRONT", 100.0, 100.0, 80.0, 45.0, 160, 90, tuple(np.eye(4).ravel()))
    meta = EpisodeMeta(episode_id=episode_id, source="nuscenes", source_dataset="test", source_id=episode_id,
                       log_id=f"log-{seed}", location="testtown", start_timestamp_us=int(t[0]), origin=origin,
                       vehicle=vehicle, tags=("day", "clear"), camera=cal if camera else None,
                       lineage={"labels": "inverse-rollout-model"}, source_files=("generated",))
    region = {"words": rng.integers(0, 2, (64, 64)).astype(np.uint16)}
    return EpisodeData(meta, tables, region)


def write_dataset(root: Path, n_episodes: int = 2, n_frames: int = 200) -> Path:
    w = DatasetWriter(root, command="test")
    for i in range(n_episodes):
        w.write_item(f"item-{i}", [make_episode(f"ep-{i:04d}", n=n_frames, seed=i)])
    w.finalize()
    return root
