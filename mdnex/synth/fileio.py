"""Atomic writes for generated files: temp file in the target folder, then rename.

Blobs are not fsynced one by one (thousands of JPEGs would spend most of the run in fsync);
a crash leaves either the old file or the complete new one, never a partial file under the
final name.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from mdnex.errors import MdnexError
from mdnex.io.atomic import write_bytes_atomic
from mdnex.paths import TMP_PREFIX


def write_atomic(path: Path, data: bytes) -> int:
    """Write ``data`` to ``path`` via ``.tmp-<name>`` + rename, without fsync. Returns the byte count."""
    path = Path(path)
    try:
        write_bytes_atomic(path, data, fsync=False, tmp=path.with_name(f"{TMP_PREFIX}{path.name}"))
    except OSError as e:
        raise MdnexError(path, f"cannot write: {e.strerror or e}") from None
    return len(data)


def write_json(path: Path, obj, indent: int | None = None) -> int:
    text = json.dumps(obj, indent=indent, separators=None if indent else (",", ":"))
    return write_atomic(path, text.encode())


def ensure_dir(path: Path) -> Path:
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise MdnexError(path, f"cannot create folder: {e.strerror or e}") from None
    if not os.access(path, os.W_OK):
        raise MdnexError(path, "folder is not writable")
    return path
