"""Atomic file writes: temp file in the same folder, (fsync,) rename. The one implementation.

A crash leaves either the old file or the complete new one under the final name, never a
partial file; a failed write removes its temp file.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from types import TracebackType

import numpy as np

from mdnex.paths import TMP_PREFIX


class AtomicFile:
    """A temp file beside ``path``: :meth:`commit` renames it onto ``path``, :meth:`abort` removes it.

    ``tmp`` fixes the temp file's path; by default a fresh ``.tmp-*`` file is created (mode as the
    umask allows: datasets are shared files). As a context manager it yields the temp path and
    commits on success, aborts on error.
    """

    def __init__(self, path: str | os.PathLike, tmp: str | os.PathLike | None = None) -> None:
        self.path = Path(path)
        if tmp is not None:
            self.tmp = Path(tmp)
            return
        fd, name = tempfile.mkstemp(prefix=TMP_PREFIX, dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(name)
        try:
            os.chmod(self.tmp, 0o666 & ~_umask())  # mkstemp creates 0600
        except BaseException:
            self.abort()
            raise

    def commit(self) -> None:
        """Rename the finished temp file onto ``path`` (removing it when that fails)."""
        try:
            os.replace(self.tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Remove the temp file, if there is one."""
        try:
            self.tmp.unlink(missing_ok=True)
        except OSError:
            pass

    def __enter__(self) -> Path:
        return self.tmp

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True,
                       tmp: str | os.PathLike | None = None) -> None:
    """Write ``data`` to ``path`` atomically, creating its folder; ``fsync=False`` skips the fsync
    (the rename stays atomic), ``tmp`` fixes the temp file's path (see :class:`AtomicFile`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with AtomicFile(path, tmp) as t, open(t, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json_atomic(path: Path, obj) -> None:
    """``obj`` as indented, key-sorted JSON (numpy values as Python ones), written atomically."""
    write_bytes_atomic(path, (json.dumps(obj, indent=2, sort_keys=True, default=_default) + "\n").encode())


def _default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def fresh_tmp_dir(final: Path, tmp_prefix: str = TMP_PREFIX) -> Path:
    """An empty ``<prefix><name>-<pid>`` folder beside ``final`` to build it in (for :func:`replace_dir`);
    a leftover of an earlier run under that name is removed first."""
    tmp = final.parent / f"{tmp_prefix}{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


def replace_dir(tmp: Path, final: Path, tmp_prefix: str = TMP_PREFIX) -> None:
    """Move the finished folder ``tmp`` to ``final``, replacing any folder there.

    The old folder is first renamed aside, so ``final`` is always either the old or the new
    complete folder, never a mix.
    """
    if final.exists():
        old = final.parent / f"{tmp_prefix}old-{final.name}-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
