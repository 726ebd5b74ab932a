"""The one error type users see: a one-line message naming the file or episode."""

from __future__ import annotations


class MdnexError(Exception):
    """A user-facing failure. ``str(err)`` is a single line naming what is wrong and where."""

    def __init__(self, where: object, what: str):
        self.where = str(where)
        self.what = " ".join(str(what).split())
        super().__init__(f"{self.where}: {self.what}")

    def __reduce__(self):
        # rebuilt from (where, what), not from the formatted message, so an error raised in a
        # worker process reaches the parent as itself
        return type(self), (self.where, self.what)


class FormatVersionError(MdnexError):
    """The dataset was written by a newer, incompatible major format version."""


def require_positive(config: object) -> None:
    """Raise ValueError unless every field of the dataclass ``config`` is a finite number > 0."""
    import dataclasses
    import math

    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{type(config).__name__}.{f.name} must be a positive number, got {v!r}")
