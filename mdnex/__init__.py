"""mdnex: dataset toolkit and benchmark harness for the MD-NEX Outdoor-Driving benchmark.

The public API, imported on first use so that ``import mdnex`` stays light:
``open_dataset`` (:class:`mdnex.io.reader.Dataset`), the plugin contract ``ModelPlugin``,
``DrivingModel``, ``EpisodeInfo``, ``Observations``, ``Actions`` (:mod:`mdnex.api`),
``load_model`` and ``ModelSpec`` (:mod:`mdnex.plugin`), ``evaluate`` (:func:`mdnex.eval.runner.evaluate`)
and its ``EvalConfig`` (:mod:`mdnex.eval.config`).
"""

from __future__ import annotations

import importlib

from mdnex.simd import pin_numpy_simd

__version__ = "0.1.0"

pin_numpy_simd()  # before numpy loads: converted bytes are the same on every CPU (mdnex.simd)

_LAZY = {"ModelPlugin": "mdnex.api", "DrivingModel": "mdnex.api", "EpisodeInfo": "mdnex.api",
         "Observations": "mdnex.api", "Actions": "mdnex.api", "load_model": "mdnex.plugin",
         "ModelSpec": "mdnex.plugin", "evaluate": "mdnex.eval.runner", "EvalConfig": "mdnex.eval.config"}


def open_dataset(path):
    """Open an MD-NEX dataset folder; see :class:`mdnex.io.reader.Dataset`."""
    from mdnex.io.reader import Dataset

    return Dataset(path)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mdnex' has no attribute {name!r}")


__all__ = ["__version__", "open_dataset", *_LAZY]
