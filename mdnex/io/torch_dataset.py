"""``torch.utils.data.Dataset`` adapter: one sample per frame with the model inputs and the label.

Sample keys (float32 tensors unless noted):
  camera  (3, H, W)  RGB in [0, 1]; ``image_size`` S gives H = W = S, or (H, W) (zeros + ``has_image``
          False without an image). JPEGs decode at a DCT-reduced size when less than full
          resolution is asked for (:func:`decode_camera`).
  bev     (C, 256, 256) uint8 stored BEV crop at the logged pose, {0, 1} (cast on the batch)
  bev_packed (C, 256 * 256 / 8) uint8 the same crop still packed (bit planes of the stored blob):
          8x fewer bytes through the collate and to the device; :func:`unpack_planes` there
  goal    (5,)  ``geometry.route.WAYPOINT_FIELDS`` (``Observations.goal``)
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

from mdnex.format.bev import decode_bev, decode_planes, unpack_layers
from mdnex.geometry.route import WAYPOINT_FIELDS

_LABELS = ["steer_rad", "speed_norm"]
_EGO_COLUMNS = ["speed_mps", "accel_mps2", "yaw_rate_radps"]


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
"""JPEG start-of-frame markers (baseline, extended, progressive, lossless; not DHT/JPG/DAC)."""
_REDUCED_MODES = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
"""libjpeg DCT-scaling decodes, largest reduction first: 1/s of each side, rounded up."""


XYZ_MAX_REDUCTION = 4
"""The DCT reduction XYZ-Drive's checkpoints were trained with (1/4, then INTER_AREA): its training
samples, DAgger samples and plugin decode with this cap, so the shipped weights see the images they
learned from."""


def jpeg_shape(jpeg: bytes) -> tuple[int, int] | None:
    """(height, width) [px] from a JPEG's start-of-frame header without decoding; None when the
    bytes are not a JPEG or the header cannot be found."""
    b = jpeg
    n = len(b)
    if n < 4 or b[0] != 0xFF or b[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= n:
        if b[i] != 0xFF:
            return None
        m = b[i + 1]
        if m == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if m == 0x01 or 0xD0 <= m <= 0xD8:  # markers without a length field
            i += 2
            continue
        if m in _SOF_MARKERS:
            if i + 9 > n:
                return None
            h, w = (b[i + 5] << 8) | b[i + 6], (b[i + 7] << 8) | b[i + 8]
            return (h, w) if h and w else None
        if m == 0xDA:  # start of scan before any frame header: not a valid JPEG
            return None
        i += 2 + ((b[i + 2] << 8) | b[i + 3])
    return None


def reduction_for(shape: tuple[int, int] | None, height: int, width: int, max_reduction: int = 8) -> int:
    """The largest libjpeg reduction s in (8, 4, 2), at most ``max_reduction``, whose decode,
    ceil(side / s), still has at least ``height`` x ``width`` pixels; 1 (full decode) when none does
    or the JPEG's size is unknown."""
    if shape is None:
        return 1
    h, w = shape
    for s, _ in _REDUCED_MODES:
        if s <= max_reduction and -(-h // s) >= height and -(-w // s) >= width:
            return s
    return 1


def decode_image(jpeg: bytes, height: int, width: int, max_reduction: int = 8) -> np.ndarray:
    """JPEG -> (height, width, 3) uint8 BGR at the requested size.

    Decodes at the smallest libjpeg DCT-scaled size (1/2, 1/4 or 1/8 of each side) that is still
    at least the requested size, then resizes the rest of the way with ``INTER_AREA``. A request
    that no reduction satisfies decodes at full resolution, so its output equals a full decode
    followed by the same resize. Raises ``cv2.error`` when the bytes do not decode.
    """
    buf = np.frombuffer(jpeg, np.uint8)
    s = reduction_for(jpeg_shape(jpeg), height, width, max_reduction)
    flag = cv2.IMREAD_COLOR if s == 1 else dict(_REDUCED_MODES)[s]
    img = cv2.imdecode(buf, flag)
    if img is not None and s > 1 and (img.shape[0] < height or img.shape[1] < width):
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)  # EXIF-rotated: the header's sides are swapped
    if img is None:
        raise cv2.error("camera image: the bytes do not decode as a JPEG")
    if img.shape[:2] != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return img


def image_hw(size: int | tuple[int, int]) -> tuple[int, int]:
    """(height, width) of an ``image_size``: an int S means a square S x S image."""
    if isinstance(size, (int, np.integer)):
        return int(size), int(size)
    h, w = size
    return int(h), int(w)


def decode_camera(jpeg: bytes, size: int | tuple[int, int], max_reduction: int = 8) -> np.ndarray:
    """JPEG -> (3, H, W) float32 RGB in [0, 1]; ``size`` is S (square) or (H, W).

    Decodes with libjpeg's DCT scaling at the smallest reduced size that still covers the request
    (see :func:`decode_image`; at most 1/``max_reduction`` of each side), then resizes with
    ``INTER_AREA``. A model must decode as it was trained: XYZ-Drive pins :data:`XYZ_MAX_REDUCTION`.
    """
    h, w = image_hw(size)
    img = decode_image(jpeg, h, w, max_reduction)
    out = img[:, :, ::-1].transpose(2, 0, 1).astype(np.float32, order="C")
    out /= 255.0
    return out


_PLANE_SHIFTS = torch.arange(7, -1, -1, dtype=torch.uint8)
"""Bit k of a plane byte is pixel 7 - k (``np.packbits`` big-endian order)."""


def unpack_planes(planes: torch.Tensor, height: int, width: int, dtype: torch.dtype = torch.uint8) -> torch.Tensor:
    """(..., C, H * W / 8) uint8 bit planes (a blob's payload) -> (..., C, H, W) {0, 1} of ``dtype``.

    Equal to ``decode_bev`` bit for bit. On the tensor's device (e.g. after ``.to("cuda")``: the
    planes are 8x smaller than the uint8 layers); CPU tensors go through ``np.unpackbits``.
    """
    shape = (*planes.shape[:-1], height, width)
    if planes.device.type == "cpu":
        bits = torch.from_numpy(np.unpackbits(np.ascontiguousarray(planes.numpy()), axis=-1).reshape(shape))
    else:
        bits = _unpack_planes_ops(planes).reshape(shape)
    return bits.to(dtype)


def _unpack_planes_ops(planes: torch.Tensor) -> torch.Tensor:
    """(..., P) uint8 -> (..., P, 8) uint8 {0, 1}, in torch ops on the tensor's device."""
    return (planes[..., None] >> _PLANE_SHIFTS.to(planes.device)) & 1


def unpack_words_torch(words: torch.Tensor, n_layers: int, dtype: torch.dtype = torch.uint8) -> torch.Tensor:
    """(..., H, W) uint16 words viewed as int16 (``torch.from_numpy(w.view(np.int16))``) -> (..., C, H, W).

    Layer k = bit k, {0, 1} of ``dtype``; equal to ``mdnex.format.bev.unpack_layers`` bit for bit.
    On the tensor's device (the arithmetic shift's sign bits are masked off); CPU tensors go
    through ``unpack_layers`` (uint8 SIMD shifts), which is several times faster there.
    """
    if words.device.type == "cpu" and words.dtype == torch.int16:
        bits = torch.from_numpy(unpack_layers(np.ascontiguousarray(words.numpy()).view(np.uint16), n_layers))
    else:
        bits = _unpack_words_ops(words, n_layers)
    return bits.to(dtype)


def _unpack_words_ops(words: torch.Tensor, n_layers: int) -> torch.Tensor:
    """(..., H, W) int16 -> (..., n_layers, H, W) {0, 1} in torch ops on the tensor's device."""
    shifts = torch.arange(n_layers, dtype=words.dtype, device=words.device).reshape(n_layers, 1, 1)
    return (words[..., None, :, :] >> shifts) & 1


class FrameDataset(torch.utils.data.Dataset):
    """Frames of the episodes of ``dataset`` (optionally one split), for training."""

    def __init__(self, dataset, split: str | None = None, inputs=("camera", "bev", "goal", "ego"),
                 image_size: int | tuple[int, int] = 224, episode_ids: list[str] | None = None,
                 cache_episodes: int = 4):
        self.ds = dataset
        self.inputs = frozenset(inputs)
        self.image_size = image_size
        self._image_hw = image_hw(image_size)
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
        cols = ["frame_index"] + _LABELS + list(WAYPOINT_FIELDS) + _EGO_COLUMNS
        fr = ep.frames(cols)
        prev_steer = np.concatenate([[0.0], fr["steer_rad"].to_numpy()[:-1]])
        arrays = {
            "goal": fr[list(WAYPOINT_FIELDS)].to_numpy(np.float32),
            "ego": np.c_[fr[_EGO_COLUMNS].to_numpy(np.float32), prev_steer.astype(np.float32)],
            "action": fr[_LABELS].to_numpy(np.float32),
        }
        if "bev" in self.inputs or "bev_packed" in self.inputs:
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
        if "bev_packed" in self.inputs:
            blob = a["bev"].get(f)
            out["bev_packed"] = torch.from_numpy(decode_planes(blob)[3].copy()) if blob is not None else None
        if "camera" in self.inputs:
            jpeg = a["camera"].get(f)
            out["has_image"] = torch.tensor(jpeg is not None)
            out["camera"] = (torch.from_numpy(decode_camera(jpeg, self.image_size)) if jpeg is not None
                             else torch.zeros(3, *self._image_hw))
        return out

