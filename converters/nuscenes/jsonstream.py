"""Streaming reader of nuScenes JSON tables: one record at a time, flat memory.

A table is one JSON list of flat objects (``v1.0-*/<table>.json``). The v1.0-trainval
``sample_data`` and ``ego_pose`` tables hold 2.6 M records each; decoding them whole into
Python dicts needs several GB, so converters stream them and keep only what they index.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

from mdnex.errors import MdnexError

CHUNK_CHARS = 1 << 20
_WS = " \t\r\n"


def iter_records(path: str | Path, chunk_chars: int = CHUNK_CHARS) -> Iterator[dict]:
    """Yield the objects of a JSON list file in order; a malformed or truncated file raises MdnexError."""
    path = Path(path)
    decoder = json.JSONDecoder()
    try:
        f = open(path, encoding="utf-8")
    except OSError as e:
        raise MdnexError(path, f"cannot open table ({e.strerror})") from None
    with f:
        buf, pos, eof, n = "", 0, False, 0

        def fill() -> bool:
            nonlocal buf, pos, eof
            more = f.read(chunk_chars)
            if not more:
                eof = True
                return False
            buf, pos = buf[pos:] + more, 0
            return True

        def skip_ws() -> str:
            nonlocal pos
            while True:
                while pos < len(buf) and buf[pos] in _WS:
                    pos += 1
                if pos < len(buf):
                    return buf[pos]
                if not fill():
                    return ""

        try:
            if skip_ws() != "[":
                raise MdnexError(path, "not a JSON list table")
            pos += 1
            first = True
            while True:
                ch = skip_ws()
                if ch == "]":
                    return
                if ch == "":
                    raise MdnexError(path, f"truncated JSON table after {n} records")
                if not first:
                    if ch != ",":
                        raise MdnexError(path, f"malformed JSON table after {n} records (expected ',')")
                    pos += 1
                    ch = skip_ws()
                    if ch == "":
                        raise MdnexError(path, f"truncated JSON table after {n} records")
                while True:
                    try:
                        obj, end = decoder.raw_decode(buf, pos)
                        break
                    except json.JSONDecodeError:
                        if eof or not fill():
                            raise MdnexError(path, f"truncated or malformed JSON record {n}") from None
                if not isinstance(obj, dict):
                    raise MdnexError(path, f"record {n} is not an object")
                pos = end
                first = False
                n += 1
                yield obj
        except UnicodeDecodeError:
            raise MdnexError(path, f"not UTF-8 text (after {n} records)") from None
