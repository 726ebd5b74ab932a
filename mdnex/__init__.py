"""mdnex: dataset toolkit and benchmark harness for the MD-NEX Outdoor-Driving benchmark.

The public API, imported on first use so that ``import mdnex`` stays light:
``open_dataset`` (:class:`mdnex.io.reader.Dataset`), the plugin contract ``ModelPlugin``,
``DrivingModel``, ``EpisodeInfo``, ``Observations``, ``Actions`` (:mod:`mdnex.api`),
``load_model`` (:mod:`mdnex.plugin`) and ``evaluate`` (:func:`mdnex.eval.runner.evaluate`).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {"ModelPlugin": "mdnex.api", "DrivingModel": "mdnex.api", "EpisodeInfo": "mdnex.api",
         "Observations": "mdnex.api", "Actions": "mdnex.api", "load_model": "mdnex.plugin",
         "evaluate": "mdnex.eval.runner"}


def open_dataset(path):
    """Open an MD-NEX dataset folder; see :class:`mdnex.io.reader.Dataset`."""
    from mdnex.io.reader import Dataset

    return Dataset(path)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mdnex' has no attribute {name!r}")


__all__ = ["__version__", "open_dataset", *_LAZY]
