"""``torch.utils.data.Dataset`` adapter: one sample per frame with the model inputs and the label.

Sample keys (float32 tensors unless noted):
  camera  (3, S, S)  RGB in [0, 1], S = ``image_size`` (zeros + ``has_image`` False without an image)
  bev     (C, 256, 256) uint8 stored BEV crop at the logged pose, {0, 1} (cast on the batch)
  goal    (5,)  ``observation.GOAL_FIELDS``
  ego     (4,)  ``observation.EGO_FIELDS`` (steer = previous frame's label)
  action  (2,)  expert steer_rad, speed_norm
  has_image (bool tensor), episode_id (str), frame_index (int)
Only the requested ``inputs`` are read from disk (column projection).
"""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np
import torch

from mdnex.raster.codec import decode_bev
from mdnex.sim.observation import GOAL_FIELDS

_LABELS = ["steer_rad", "speed_norm"]
_EGO_COLUMNS = ["speed_mps", "accel_mps2", "yaw_rate_radps"]


def decode_camera(jpeg: bytes, size: int) -> np.ndarray:
    """JPEG -> (3, size, size) float32 RGB in [0, 1]. Uses reduced decoding before the resize."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1), dtype=np.float32) / 255.0


class FrameDataset(torch.utils.data.Dataset):
    """Frames of the episodes of ``dataset`` (optionally one split), for training."""

    def __init__(self, dataset, split: str | None = None, inputs=("camera", "bev", "goal", "ego"),
                 image_size: int = 224, episode_ids: list[str] | None = None, cache_episodes: int = 4):
        self.ds = dataset
        self.inputs = frozenset(inputs)
        self.image_size = image_size
        ids = episode_ids if episode_ids is not None else dataset.episode_ids(split)
        df = dataset.episodes.set_index("episode_id").loc[ids]
        self.episode_ids = list(ids)
        counts = df["n_frames"].to_numpy()
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        self._cache: OrderedDict = OrderedDict()
        self._cache_size = cache_episodes

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _episode_arrays(self, k: int) -> dict:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        ep = self.ds.episode(self.episode_ids[k])
        cols = ["frame_index"] + _LABELS + list(GOAL_FIELDS) + _EGO_COLUMNS
        fr = ep.frames(cols)
        prev_steer = np.concatenate([[0.0], fr["steer_rad"].to_numpy()[:-1]])
        arrays = {
            "goal": fr[list(GOAL_FIELDS)].to_numpy(np.float32),
            "ego": np.c_[fr[_EGO_COLUMNS].to_numpy(np.float32), prev_steer.astype(np.float32)],
            "action": fr[_LABELS].to_numpy(np.float32),
        }
        if "bev" in self.inputs:
            idx, blobs = ep.bev_blobs()
            arrays["bev"] = dict(zip(idx.tolist(), blobs))
        if "camera" in self.inputs:
            arrays["camera"] = ep.camera_jpeg()
        self._cache[k] = arrays
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    def __getitem__(self, i: int) -> dict:
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        f = int(i - self._starts[k])
        a = self._episode_arrays(k)
        out = {"episode_id": self.episode_ids[k], "frame_index": f,
               "action": torch.tensor(a["action"][f])}
        if "goal" in self.inputs:
            out["goal"] = torch.tensor(a["goal"][f])
        if "ego" in self.inputs:
            out["ego"] = torch.tensor(a["ego"][f])
        if "bev" in self.inputs:
            blob = a["bev"].get(f)
            out["bev"] = torch.from_numpy(decode_bev(blob)) if blob is not None else None
        if "camera" in self.inputs:
            jpeg = a["camera"].get(f)
            out["has_image"] = torch.tensor(jpeg is not None)
            out["camera"] = (torch.from_numpy(decode_camera(jpeg, self.image_size)) if jpeg is not None
                             else torch.zeros(3, self.image_size, self.image_size))
        return out

