"""Episode selection and observations at the logged pose (open loop keeps the logged observations).

``sensors`` in open loop: the logged rear-axle position, yaw rate, acceleration and speed plus the
episode's seeded noise (:mod:`mdnex.sim.sensors`), the same noise closed loop adds at a frame.

``bev`` of an episode without a map (lineage ``has_map`` false: BDD-X clips) is an all-zero crop,
"no map": every layer empty, as a crop far from any road would be. Such an episode stores no crops
at all, so open loop and explanation scoring can run a model that declares ``bev`` on it; a
map episode missing a crop is still an error. Closed loop refuses map-less episodes
(:func:`mdnex.eval.runner._refuse_mapless`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.format.bev import decode_bev
from mdnex.sim.observation import CAN_FIELDS, EGO_FIELDS, GOAL_FIELDS, Observations
from mdnex.sim.sensors import batch_noise, has_canyon_tag


def select_episode_ids(ds, split: str | None) -> list[str]:
    """Sorted episode ids of a split (all episodes when ``split`` is None or "all")."""
    df = ds.episodes
    if split not in (None, "all"):
        df = df[df["split"] == split]
        if df.empty:
            have = ", ".join(sorted(set(ds.episodes["split"]))) or "none"
            raise MdnexError(ds.root, f"no episodes in split {split!r} (splits present: {have})")
    if df.empty:
        raise MdnexError(ds.root, "the dataset has no episodes")
    return sorted(df["episode_id"].tolist())


def _f32(df: pd.DataFrame, cols: Sequence[str]) -> np.ndarray:
    return df[list(cols)].astype("float64").fillna(np.nan).to_numpy(np.float32)


@dataclass
class LoggedEpisode:
    """One episode's logged observation columns, ready to slice per frame (BEV kept packed)."""

    episode_id: str
    frame_index: np.ndarray      # (N,) int32
    pose: np.ndarray             # (N, 3) x_m, y_m, yaw_rad
    speed: np.ndarray            # (N,) logged speed [m/s]
    goal: np.ndarray | None      # (N, 5) float32
    ego: np.ndarray | None       # (N, 4) float32
    can: np.ndarray | None       # (N, 4) float32
    jpeg: dict[int, bytes] | None
    bev_blobs: dict[int, bytes] | None
    labels: np.ndarray           # (N, 2) expert steer_rad, speed_norm
    sensors: np.ndarray | None = None  # (N, 6) float64 SENSOR_FIELDS
    has_map: bool = True         # False: no map, ``bev`` is the all-zero "no map" crop

    @property
    def n_frames(self) -> int:
        return len(self.frame_index)


def load_logged(ep, inputs: frozenset[str]) -> LoggedEpisode:
    """Read only the columns and blobs the declared inputs need."""
    cols = ["frame_index", "x_m", "y_m", "yaw_rad", "steer_rad", "speed_norm", "speed_mps", "accel_mps2",
            "yaw_rate_radps"]
    if "goal" in inputs:
        cols += list(GOAL_FIELDS)
    if "can" in inputs:
        cols += list(CAN_FIELDS)
    fr = ep.frames(list(dict.fromkeys(cols)))
    labels = fr[["steer_rad", "speed_norm"]].to_numpy(np.float64)
    ego = None
    if "ego" in inputs:
        ego = _f32(fr, EGO_FIELDS[:3])
        # the wheel angle last applied: the expert's previous command (none before the first frame)
        prev_steer = np.concatenate([[0.0], labels[:-1, 0]]).astype(np.float32)
        ego = np.c_[ego, prev_steer]
    bev = None
    has_map = has_map_of(ep)
    if "bev" in inputs and has_map:
        idx, blobs = ep.bev_blobs()
        bev = {int(i): b for i, b in zip(idx, blobs)}
    sensors = None
    if "sensors" in inputs:
        fi = fr["frame_index"].to_numpy(np.int64)
        n = int(fi.max()) + 1 if len(fi) else 1
        noise = batch_noise([ep.episode_id], [n], _dt_s(), [has_canyon_tag(ep.meta.get("tags"))])
        col = fr[["x_m", "y_m", "yaw_rate_radps", "accel_mps2", "speed_mps"]].astype("float64").to_numpy(np.float64,
                                                                                                      na_value=np.nan)
        sensors = noise.measure(np.zeros(len(fi), np.int64), fi, *col.T)
    return LoggedEpisode(
        episode_id=ep.episode_id, frame_index=fr["frame_index"].to_numpy(np.int32),
        pose=fr[["x_m", "y_m", "yaw_rad"]].to_numpy(np.float64), speed=fr["speed_mps"].to_numpy(np.float64),
        goal=_f32(fr, GOAL_FIELDS) if "goal" in inputs else None, ego=ego,
        can=_f32(fr, CAN_FIELDS) if "can" in inputs else None,
        jpeg=ep.camera_jpeg() if "camera" in inputs else None, bev_blobs=bev, labels=labels, sensors=sensors,
        has_map=has_map)


def has_map_of(ep) -> bool:
    """False when the episode's lineage says ``has_map`` false (no map, no BEV crops stored)."""
    return ep.lineage.get("has_map", True) is not False


def no_map_bev(n_layers: int) -> np.ndarray:
    """The "no map" BEV crop: (n_layers, BEV_SIZE_PX, BEV_SIZE_PX) uint8 zeros."""
    return np.zeros((n_layers, C.BEV_SIZE_PX, C.BEV_SIZE_PX), np.uint8)


def _dt_s() -> float:
    """The frame step of stored episodes [s] (10 Hz)."""
    return float(C.DT_S)


def logged_observations(eps: Sequence[LoggedEpisode], rows: Sequence[int], inputs: frozenset[str],
                        n_layers: int) -> Observations:
    """Observations of episode ``eps[k]`` at its frame row ``rows[k]``, at the logged pose."""
    ids = tuple(e.episode_id for e in eps)
    fi = np.array([e.frame_index[r] for e, r in zip(eps, rows)], dtype=np.int32)
    kw: dict = {"episode_ids": ids, "frame_index": fi,
                "pose": np.stack([e.pose[r] for e, r in zip(eps, rows)])}
    if "goal" in inputs:
        kw["goal"] = np.stack([e.goal[r] for e, r in zip(eps, rows)])
    if "ego" in inputs:
        kw["ego"] = np.stack([e.ego[r] for e, r in zip(eps, rows)])
    if "can" in inputs:
        kw["can"] = np.stack([e.can[r] for e, r in zip(eps, rows)])
    if "sensors" in inputs:
        kw["sensors"] = np.stack([e.sensors[r] for e, r in zip(eps, rows)]) if len(eps) else np.zeros((0, 6))
    if "camera" in inputs:
        kw["camera_jpeg"] = tuple(e.jpeg.get(int(f)) for e, f in zip(eps, fi))
        kw["camera_age_s"] = np.array([0.0 if j is not None else np.nan for j in kw["camera_jpeg"]])
        kw["camera_stale"] = np.zeros(len(eps), bool)  # the logged pose is the camera's pose
    if "bev" in inputs:
        crops = []
        for e, f in zip(eps, fi):
            if not e.has_map:
                crops.append(no_map_bev(n_layers))
                continue
            blob = e.bev_blobs.get(int(f))
            if blob is None:
                raise MdnexError(f"episode {e.episode_id} frame {int(f)}", "no stored BEV crop")
            crops.append(decode_bev(blob))
        kw["bev"] = np.stack(crops) if crops else np.zeros((0, n_layers, C.BEV_SIZE_PX, C.BEV_SIZE_PX), np.uint8)
    return Observations(**kw)
