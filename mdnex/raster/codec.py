"""Packed BEV crop blobs: one bit per layer per pixel.

A blob is ``b"MDB1" | n_layers (u8) | height (u16 LE) | width (u16 LE)`` followed by
``height*width`` little-endian uint16 words, bit k = layer k of ``constants.BEV_LAYERS``.
Row 0 is the far edge ahead of the ego, column 0 its left edge (heading up).
"""

from __future__ import annotations

import struct

import numpy as np

MAGIC = b"MDB1"
_HEADER = struct.Struct("<4sBHH")


def pack_layers(layers: np.ndarray) -> np.ndarray:
    """(C, H, W) bool/0-1 -> (H, W) uint16 bit planes (C <= 16)."""
    layers = np.asarray(layers)
    c = layers.shape[0]
    if c > 16:
        raise ValueError(f"at most 16 layers can be packed, got {c}")
    bits = np.zeros(layers.shape[1:] + (16,), dtype=bool)
    bits[..., :c] = np.moveaxis(layers.astype(bool), 0, -1)
    return np.packbits(bits, axis=-1, bitorder="little").view("<u2")[..., 0]


def unpack_layers(words: np.ndarray, n_layers: int) -> np.ndarray:
    """(H, W) uint16 bit planes -> (n_layers, H, W) uint8 in {0, 1}."""
    b = np.ascontiguousarray(words, dtype="<u2").view(np.uint8).reshape(words.shape + (2,))
    bits = np.unpackbits(b, axis=-1, bitorder="little")[..., :n_layers]
    return np.ascontiguousarray(np.moveaxis(bits, -1, 0))


def encode_bev(layers: np.ndarray) -> bytes:
    """(C, H, W) binary layers -> blob bytes."""
    c, h, w = layers.shape
    return _HEADER.pack(MAGIC, c, h, w) + pack_layers(layers).tobytes()


def encode_words(words: np.ndarray, n_layers: int) -> bytes:
    """Already packed (H, W) uint16 words -> blob bytes."""
    h, w = words.shape
    return _HEADER.pack(MAGIC, n_layers, h, w) + np.ascontiguousarray(words, dtype="<u2").tobytes()


def decode_bev(blob: bytes) -> np.ndarray:
    """Blob bytes -> (C, H, W) uint8 in {0, 1}. Raises ValueError on a malformed blob."""
    if len(blob) < _HEADER.size:
        raise ValueError("BEV blob shorter than its header")
    magic, c, h, w = _HEADER.unpack_from(blob)
    if magic != MAGIC:
        raise ValueError(f"BEV blob has magic {magic!r}, expected {MAGIC!r}")
    if len(blob) != _HEADER.size + 2 * h * w:
        raise ValueError(f"BEV blob holds {len(blob) - _HEADER.size} payload bytes, expected {2 * h * w}")
    words = np.frombuffer(blob, dtype="<u2", offset=_HEADER.size).reshape(h, w)
    return unpack_layers(words, c)
