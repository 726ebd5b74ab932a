"""Content fingerprints: sha256 over canonical table bytes and blobs.

Tables are hashed from their logical content, so the fingerprint depends on the data
only (not on Parquet writer version, compression or chunking).
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pyarrow as pa


def table_digest(h: hashlib._Hash, name: str, table: pa.Table) -> None:
    """Feed a table's content into ``h``: per column its name, type, validity and values.

    Values are hashed from their logical content (numpy buffers for fixed-width columns,
    length-prefixed bytes for strings and blobs, JSON for nested lists), so physical
    layout differences (chunking, offsets under nulls) do not change the digest.
    """
    h.update(f"{name}|{table.num_rows}\0".encode())
    for field, col in zip(table.schema, table.columns):
        h.update(f"{field.name}:{_type_name(field.type)}\0".encode())
        arr = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
        valid = arr.is_valid().to_numpy(zero_copy_only=False)
        h.update(np.packbits(valid).tobytes())
        t = field.type
        if pa.types.is_binary(t) or pa.types.is_string(t) or pa.types.is_large_binary(t):
            for v in arr.to_pylist():
                b = b"" if v is None else (v.encode() if isinstance(v, str) else v)
                h.update(len(b).to_bytes(8, "little"))
                h.update(b)
        elif pa.types.is_nested(t):
            h.update(json.dumps(arr.to_pylist(), default=str).encode())
        else:
            vals = arr.fill_null(False if pa.types.is_boolean(t) else 0).to_numpy(zero_copy_only=False)
            h.update(np.ascontiguousarray(vals).tobytes())


def _type_name(t: pa.DataType) -> str:
    """Type name without list item field names (Parquet renames ``item`` to ``element``)."""
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return f"list<{_type_name(t.value_type)}>"
    return str(t)


def episode_fingerprint(row: dict, tables: dict[str, pa.Table], region: dict[str, np.ndarray] | None) -> str:
    """sha256 hex over the episode row, every table and the region arrays.

    ``fingerprint`` and ``split`` are left out: a split is an assignment of the episode, not
    its content, so re-splitting a dataset keeps every episode fingerprint.
    """
    h = hashlib.sha256()
    meta = {k: v for k, v in row.items() if k not in ("fingerprint", "split")}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    for name in sorted(tables):
        table_digest(h, name, tables[name])
    for key in sorted(region or {}):
        a = np.ascontiguousarray(region[key])
        h.update(f"{key}|{a.dtype.str}|{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def dataset_fingerprint(episode_fingerprints: dict[str, str]) -> str:
    """sha256 over sorted (episode_id, fingerprint) pairs."""
    h = hashlib.sha256()
    for eid in sorted(episode_fingerprints):
        h.update(f"{eid}:{episode_fingerprints[eid]}\n".encode())
    return h.hexdigest()


def file_sha256(path) -> str:
    """sha256 hex of a file's bytes, read in 1 MiB blocks (checkpoints are hundreds of MiB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
