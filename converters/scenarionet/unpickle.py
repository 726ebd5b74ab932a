"""A restricted unpickler for ScenarioNet "SD" files: plain data and numpy arrays only.

``find_class`` admits an explicit allow-list: numpy array / dtype / scalar reconstruction,
builtin data types, ``collections.defaultdict`` (loaded as a plain ``dict``) and the
``ScenarioDescription`` dict subclass (loaded as a plain ``dict``). Every other global is
refused with :class:`MdnexError` before anything is called, so a pickle that would run code
(``os.system``, ``builtins.eval``, ``subprocess.Popen``, ...) fails without side effects.
"""

from __future__ import annotations

import copyreg
import io
import pickle
from pathlib import Path

import numpy as np

from mdnex.errors import MdnexError


class _PlainDict(dict):
    """Stand-in for dict subclasses (ScenarioDescription); accepts pickle BUILD state."""

    def __setstate__(self, state) -> None:
        if isinstance(state, dict):
            self.update(state)


def _defaultdict_as_dict(*_args) -> dict:
    """``collections.defaultdict(factory)`` -> ``{}``: the items follow as SETITEMS."""
    return {}


def _numpy_reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct, scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct, scalar  # type: ignore[no-redef]
    return _reconstruct, scalar


_RECONSTRUCT, _SCALAR = _numpy_reconstruct()
_SAFE_BUILTINS = {name: getattr(__import__("builtins"), name) for name in (
    "dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str", "bytes", "bytearray",
    "bool", "slice", "range")}
ALLOWED: dict[tuple[str, str], object] = {
    ("numpy.core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy._core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy.core.multiarray", "scalar"): _SCALAR,
    ("numpy._core.multiarray", "scalar"): _SCALAR,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("collections", "defaultdict"): _defaultdict_as_dict,
    ("collections", "OrderedDict"): dict,
    ("copyreg", "_reconstructor"): copyreg._reconstructor,
    **{("builtins", n): f for n, f in _SAFE_BUILTINS.items()},
    **{("__builtin__", n): f for n, f in _SAFE_BUILTINS.items()},
}
SCENARIO_DESCRIPTION_MODULES = ("scenarionet", "metadrive")
"""``ScenarioDescription`` from these packages is loaded as a plain dict."""


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler whose globals come only from :data:`ALLOWED`."""

    def __init__(self, file, where: str):
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str):
        hit = ALLOWED.get((module, name))
        if hit is not None:
            return hit
        if name == "ScenarioDescription" and module.split(".")[0] in SCENARIO_DESCRIPTION_MODULES:
            return _PlainDict
        if module.startswith("numpy") and name.startswith("dtype") or (module, name) == ("numpy", "dtypes"):
            return np.dtype
        raise MdnexError(self.where, f"pickle refers to {module}.{name}, which is not allowed "
                                     "(only numpy arrays and builtin data types are loaded)")

    def persistent_load(self, pid):
        raise MdnexError(self.where, "pickle uses persistent ids, which are not allowed")


def _plain(obj):
    """Replace dict stand-ins by plain dicts, recursively (numpy arrays are left as they are)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_plain(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_plain(v) for v in obj)
    return obj


def loads(data: bytes, where: str = "<bytes>"):
    """Unpickle ``data`` with the allow-list; any refusal or damage raises MdnexError."""
    try:
        return _plain(RestrictedUnpickler(io.BytesIO(data), where).load())
    except MdnexError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            OverflowError, MemoryError) as e:
        raise MdnexError(where, f"unreadable pickle ({type(e).__name__}: {' '.join(str(e).split())[:160]})") from None


def load(path: str | Path):
    """Unpickle a file with the allow-list."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MdnexError(path, f"cannot read ({e.strerror or e})") from None
    return loads(data, str(path))
