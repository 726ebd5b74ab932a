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


_SHIFTS = np.arange(8, dtype=np.uint8).reshape(8, 1, 1)


def unpack_layers(words: np.ndarray, n_layers: int | None = None, out: np.ndarray | None = None,
                  bits: list[int] | None = None) -> np.ndarray:
    """(..., H, W) uint16 words -> (..., C, H, W) uint8 in {0, 1} (into ``out`` if given).

    The layers are bits ``0 .. n_layers - 1``, or the listed ``bits`` in their order. The words
    are split into their low and high bytes first, so every shift runs on uint8 (SIMD, no casting
    loop); ``out`` may be a view (e.g. ``batch[k, :C]``).
    """
    words = np.asarray(words, dtype=np.uint16)
    bits = list(range(n_layers)) if bits is None else [int(b) for b in bits]
    if out is None:
        out = np.empty(words.shape[:-2] + (len(bits),) + words.shape[-2:], dtype=np.uint8)
    if not bits:
        return out
    lo = words.astype(np.uint8)  # bits 0..7
    hi = (words >> np.uint16(8)).astype(np.uint8) if max(bits) >= 8 else None
    run = len(bits) if bits == list(range(len(bits))) else 0
    if run:  # bits 0 .. n-1 (the usual case): one broadcast shift per source byte
        n_lo = min(run, 8)
        np.right_shift(lo[..., None, :, :], _SHIFTS[:n_lo], out=out[..., :n_lo, :, :], casting="unsafe")
        if run > 8:
            np.right_shift(hi[..., None, :, :], _SHIFTS[:min(run, 16) - 8], out=out[..., 8:min(run, 16), :, :],
                           casting="unsafe")
        if run > 16:
            out[..., 16:, :, :] = 0
    else:
        for k, b in enumerate(bits):
            if 0 <= b < 16:
                np.right_shift(lo if b < 8 else hi, np.uint8(b & 7), out=out[..., k, :, :], casting="unsafe")
            else:
                out[..., k, :, :] = 0
    np.bitwise_and(out, 1, out=out)
    return out


def pack_planes(words: np.ndarray, n_layers: int) -> np.ndarray:
    """(..., H, W) uint16 words -> (..., n_layers, H * W / 8) uint8 bit planes.

    Plane k is ``np.packbits`` (big-endian bit order) of layer k's H x W pixels in C order: the
    payload of a blob, byte for byte, without unpacking the words to a (C, H, W) stack first.
    """
    words = np.asarray(words, dtype=np.uint16)
    h, w = words.shape[-2:]
    if (h * w) % 8:
        raise ValueError("BEV crop pixel count must be a multiple of 8")
    lead = words.shape[:-2]
    flat = words.reshape((-1, h * w))
    out = np.empty((len(flat), n_layers, h * w // 8), dtype=np.uint8)
    tmp = np.empty(h * w, dtype=np.uint8)
    for t, crop in enumerate(flat):  # crop by crop: its bytes stay in cache for all planes
        lo = crop.astype(np.uint8)
        hi = (crop >> np.uint16(8)).astype(np.uint8) if n_layers > 8 else None
        for k in range(n_layers):
            if k >= 16:
                out[t, k] = 0
                continue
            np.bitwise_and(lo if k < 8 else hi, np.uint8(1 << (k & 7)), out=tmp)
            out[t, k] = np.packbits(tmp)
    return out.reshape(lead + (n_layers, h * w // 8))


def encode_bev(layers: np.ndarray) -> bytes:
    """(C, H, W) binary layers -> blob bytes (H * W must be a multiple of 8)."""
    c, h, w = layers.shape
    if (h * w) % 8:
        raise ValueError("BEV crop pixel count must be a multiple of 8")
    return _HEADER.pack(MAGIC, c, h, w) + np.packbits(np.asarray(layers, dtype=bool)).tobytes()


def encode_words(words: np.ndarray, n_layers: int) -> bytes:
    """(H, W) uint16 words (bit k = layer k) -> blob bytes (the same bytes as ``encode_bev`` of the layers)."""
    return encode_words_batch(np.asarray(words)[None], n_layers)[0]


def encode_words_batch(words: np.ndarray, n_layers: int) -> list[bytes]:
    """(N, H, W) uint16 words -> N blobs, packed straight from the words (:func:`pack_planes`)."""
    words = np.asarray(words, dtype=np.uint16)
    n, h, w = words.shape
    header = _HEADER.pack(MAGIC, n_layers, h, w)
    planes = pack_planes(words, n_layers)
    return [header + planes[t].tobytes() for t in range(n)]


def decode_bev(blob: bytes) -> np.ndarray:
    """Blob bytes -> (C, H, W) uint8 in {0, 1}. Raises ValueError on a malformed blob."""
    c, h, w, planes = decode_planes(blob)
    return np.unpackbits(planes).reshape(c, h, w)


def decode_planes(blob: bytes) -> tuple[int, int, int, np.ndarray]:
    """Blob bytes -> (C, H, W, planes): planes (C, H * W / 8) uint8, a read-only view of the blob.

    For consumers that unpack elsewhere (e.g. on the model's device with
    ``mdnex.io.torch_dataset.unpack_planes``). Raises ValueError on a malformed blob.
    """
    if blob is None or len(blob) < _HEADER.size:
        raise ValueError("BEV blob missing or shorter than its header")
    magic, c, h, w = _HEADER.unpack_from(blob)
    if magic != MAGIC:
        raise ValueError(f"BEV blob has magic {magic!r}, expected {MAGIC!r}")
    if len(blob) != _HEADER.size + c * h * w // 8:
        raise ValueError(f"BEV blob holds {len(blob) - _HEADER.size} payload bytes, expected {c * h * w // 8}")
    if (h * w) % 8:
        raise ValueError("BEV blob pixel count is not a multiple of 8")
    return c, h, w, np.frombuffer(blob, np.uint8, offset=_HEADER.size).reshape(c, h * w // 8)
