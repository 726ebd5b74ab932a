"""Lossless JSON form of result records (dataclasses, numpy arrays), without pickle.

A dataclass is written under its name in :data:`RECORD_TYPES` and decoding rebuilds only those
classes, so a results folder can never make the reader import code, and moving a class keeps
old result files readable.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from mdnex.errors import MdnexError
from mdnex.metrics.outcome import EpisodeOutcome, Infraction

RECORD_TYPES: dict[str, type] = {"EpisodeOutcome": EpisodeOutcome, "Infraction": Infraction}
"""Every class a result record may hold, by the name result files give it."""
_NAMES = {cls: name for name, cls in RECORD_TYPES.items()}
_LEGACY_PATHS = {"mdnex.metrics.outcome:EpisodeOutcome": "EpisodeOutcome",
                 "mdnex.metrics.outcome:Infraction": "Infraction"}
"""Result files of schema version 1 name the same classes by module path."""


def encode(obj: Any) -> Any:
    """A JSON-serialisable form of ``obj`` that :func:`decode` turns back into an equal object."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        name = _NAMES.get(type(obj))
        if name is None:
            raise TypeError(f"{type(obj).__name__} is not a registered result record type")
        return {"__dataclass__": name,
                "fields": {f.name: encode(getattr(obj, f.name)) for f in dataclasses.fields(obj)}}
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            return {"__ndarray__": [encode(v) for v in obj.ravel().tolist()], "dtype": "object",
                    "shape": list(obj.shape)}
        return {"__ndarray__": [_float(v) for v in obj.ravel().tolist()], "dtype": obj.dtype.str,
                "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return encode(obj.item())
    if isinstance(obj, float):
        return _float(obj)
    if isinstance(obj, tuple):
        return {"__tuple__": [encode(v) for v in obj]}
    if isinstance(obj, (set, frozenset)):
        return {"__set__": sorted((encode(v) for v in obj), key=repr)}
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj):
            if any(k.startswith("__") for k in obj):
                return {"__dict__": [[k, encode(v)] for k, v in obj.items()]}
            return {k: encode(v) for k, v in obj.items()}
        return {"__dict__": [[encode(k), encode(v)] for k, v in obj.items()]}
    if isinstance(obj, list):
        return [encode(v) for v in obj]
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    raise TypeError(f"cannot encode {type(obj).__name__} in a result record")


def _float(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return {"__float__": repr(v)}
    return v


def _resolve(name: str) -> type:
    cls = RECORD_TYPES.get(_LEGACY_PATHS.get(name, name))
    if cls is None:
        raise MdnexError(name, "result record names a class that is not a registered record type")
    return cls


def decode(data: Any) -> Any:
    """Inverse of :func:`encode`."""
    if isinstance(data, list):
        return [decode(v) for v in data]
    if not isinstance(data, dict):
        return data
    if "__dataclass__" in data:
        cls = _resolve(data["__dataclass__"])
        fields = {k: decode(v) for k, v in data["fields"].items()}
        init = {f.name for f in dataclasses.fields(cls) if f.init}
        obj = cls(**{k: v for k, v in fields.items() if k in init})
        for k, v in fields.items():
            if k not in init:
                object.__setattr__(obj, k, v)
        return obj
    if "__ndarray__" in data:
        if data["dtype"] == "object":
            arr = np.empty(len(data["__ndarray__"]), dtype=object)
            arr[:] = [decode(v) for v in data["__ndarray__"]]
            return arr.reshape(data["shape"])
        vals = [float(v["__float__"]) if isinstance(v, dict) else v for v in data["__ndarray__"]]
        return np.array(vals, dtype=np.dtype(data["dtype"])).reshape(data["shape"])
    if "__float__" in data:
        return float(data["__float__"])
    if "__tuple__" in data:
        return tuple(decode(v) for v in data["__tuple__"])
    if "__set__" in data:
        return {decode(v) for v in data["__set__"]}
    if "__dict__" in data:
        return {_hashable(decode(k)): decode(v) for k, v in data["__dict__"]}
    return {k: decode(v) for k, v in data.items()}


def _hashable(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v
