"""Packed BEV crop blobs: one bit per layer per pixel, stored as bit planes.

A blob is ``b"MDB2" | n_layers (u8) | height (u16 LE) | width (u16 LE)`` followed by
``n_layers * height * width / 8`` bytes: ``np.packbits`` of the (C, H, W) layer stack in
C order (big-endian bit order), so decoding is one ``np.unpackbits`` and a reshape.
Layer k is ``constants.BEV_LAYERS[k]``. Row 0 is the far edge ahead of the ego, column 0
its left edge (heading up). Region rasters use a different, warp-friendly packing
(``pack_layers``: one uint16 word per pixel, bit k = layer k).
"""

from __future__ import annotations

import struct

import numpy as np

MAGIC = b"MDB2"
_HEADER = struct.Struct("<4sBHH")


def pack_layers(layers: np.ndarray) -> np.ndarray:
    """(C, H, W) bool/0-1 -> (H, W) uint16 words, bit k = layer k (C <= 16)."""
    layers = np.asarray(layers)
    c = layers.shape[0]
    if c > 16:
        raise ValueError(f"at most 16 layers can be packed, got {c}")
    bits = np.zeros(layers.shape[1:] + (16,), dtype=bool)
    bits[..., :c] = np.moveaxis(layers.astype(bool), 0, -1)
    return np.packbits(bits, axis=-1, bitorder="little").view("<u2")[..., 0]


def unpack_layers(words: np.ndarray, n_layers: int | None = None, out: np.ndarray | None = None,
                  bits: list[int] | None = None) -> np.ndarray:
    """(..., H, W) uint16 words -> (..., C, H, W) uint8 in {0, 1} (into ``out`` if given).

    The layers are bits ``0 .. n_layers - 1``, or the listed ``bits`` in their order.
    """
    words = np.asarray(words, dtype=np.uint16)
    shifts = np.asarray(range(n_layers) if bits is None else bits, dtype=np.uint16)
    if out is None:
        out = np.empty(words.shape[:-2] + (len(shifts),) + words.shape[-2:], dtype=np.uint8)
    # shift in uint16 straight into the uint8 output, then keep bit 0: no wide temporary
    np.right_shift(words[..., None, :, :], shifts.reshape(-1, 1, 1), out=out, casting="unsafe")
    np.bitwise_and(out, 1, out=out)
    return out


def encode_bev(layers: np.ndarray) -> bytes:
    """(C, H, W) binary layers -> blob bytes (H * W must be a multiple of 8)."""
    c, h, w = layers.shape
    if (h * w) % 8:
        raise ValueError("BEV crop pixel count must be a multiple of 8")
    return _HEADER.pack(MAGIC, c, h, w) + np.packbits(np.asarray(layers, dtype=bool)).tobytes()


def encode_words(words: np.ndarray, n_layers: int) -> bytes:
    """(H, W) uint16 words (bit k = layer k) -> blob bytes."""
    return encode_bev(unpack_layers(words, n_layers))


def decode_bev(blob: bytes) -> np.ndarray:
    """Blob bytes -> (C, H, W) uint8 in {0, 1}. Raises ValueError on a malformed blob."""
    if blob is None or len(blob) < _HEADER.size:
        raise ValueError("BEV blob missing or shorter than its header")
    magic, c, h, w = _HEADER.unpack_from(blob)
    if magic != MAGIC:
        raise ValueError(f"BEV blob has magic {magic!r}, expected {MAGIC!r}")
    if len(blob) != _HEADER.size + c * h * w // 8:
        raise ValueError(f"BEV blob holds {len(blob) - _HEADER.size} payload bytes, expected {c * h * w // 8}")
    bits = np.unpackbits(np.frombuffer(blob, np.uint8, offset=_HEADER.size))
    return bits.reshape(c, h, w)
