"""The one error type users see: a one-line message naming the file or episode."""

from __future__ import annotations


class MdnexError(Exception):
    """A user-facing failure. ``str(err)`` is a single line naming what is wrong and where."""

    def __init__(self, where: object, what: str):
        self.where = str(where)
        self.what = " ".join(str(what).split())
        super().__init__(f"{self.where}: {self.what}")


class FormatVersionError(MdnexError):
    """The dataset was written by a newer, incompatible major format version."""
