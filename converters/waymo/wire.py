"""Protobuf wire scanning: which Waymo message a TFRecord payload holds, without parsing it.

Only top-level tags are walked (length-delimited payloads are skipped), so detection costs
microseconds even for multi-megabyte records.
"""

from __future__ import annotations

RECORD_TYPES = ("scenario", "frame", "tf_example", "e2ed_frame")


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def top_level_fields(buf: bytes, limit: int = 4096) -> list[tuple[int, int, int, int]]:
    """(field_number, wire_type, value_start, value_end) of up to ``limit`` top-level fields.

    Raises ValueError when the bytes are not a well-formed protobuf message.
    """
    out = []
    pos, n = 0, len(buf)
    while pos < n and len(out) < limit:
        key, pos = _varint(buf, pos)
        field, wt = key >> 3, key & 7
        if field == 0:
            raise ValueError("field number 0")
        start = pos
        if wt == 0:
            _, pos = _varint(buf, pos)
        elif wt == 1:
            pos += 8
        elif wt == 2:
            ln, start = _varint(buf, pos)
            pos = start + ln
        elif wt == 5:
            pos += 4
        else:
            raise ValueError(f"unsupported wire type {wt}")
        if pos > n:
            raise ValueError("field runs past the end")
        out.append((field, wt, start, pos))
    return out


def _looks_like_feature_map(buf: bytes, fields) -> bool:
    """tf.Example: Features(1) -> map entries(1) whose key(1) is a text feature name."""
    if not fields or any(f != 1 or wt != 2 for f, wt, _, _ in fields):
        return False
    _, _, s, e = fields[0]
    inner = top_level_fields(buf[s:e], limit=1)
    if not inner or inner[0][:2] != (1, 2):
        return False
    entry = buf[s:e][inner[0][2]:inner[0][3]]
    ef = top_level_fields(entry, limit=1)
    if not ef or ef[0][:2] != (1, 2):
        return False
    try:
        key = entry[ef[0][2]:ef[0][3]].decode("utf-8")
    except UnicodeDecodeError:
        return False
    return key.isprintable() and len(key) > 0


def detect_record_type(payload: bytes) -> str | None:
    """One of :data:`RECORD_TYPES`, or None when the payload is none of them."""
    try:
        fields = top_level_fields(payload)
    except ValueError:
        return None
    kinds = {(f, wt) for f, wt, _, _ in fields}
    if not kinds:
        return None
    if (6, 0) in kinds or (10, 0) in kinds or (1, 1) in kinds or {(2, 2), (8, 2)} <= kinds:
        return "scenario"
    if (2, 0) in kinds and (1, 2) in kinds:
        return "frame"
    if (1, 2) in kinds and ((6, 2) in kinds or (5, 2) in kinds or (7, 0) in kinds):
        return "e2ed_frame"
    try:
        if _looks_like_feature_map(payload, fields):
            return "tf_example"
    except ValueError:
        return None
    if (1, 2) in kinds and ((3, 2) in kinds or (4, 2) in kinds):
        return "frame"
    return None
