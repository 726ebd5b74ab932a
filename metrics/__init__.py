"""MD-NEX metric rules: SR, SPL, Collision Rate and the infractions behind them.

``summarize``, ``paired_bootstrap``, ``EpisodeOutcome`` and ``Infraction`` are importable
from here; they load on first use so that ``mdnex.metrics.rules`` stays light.

Installed as ``mdnex.metrics`` (the folder is mapped in pyproject.toml).
"""

# pyproject.toml maps this folder to mdnex.metrics; importing it by its bare folder name (possible
# from the repository root) would load a second copy of every module.
if __name__ != "mdnex.metrics":
    raise ImportError(f"import the metrics/ folder as mdnex.metrics, not as {__name__}")


_LAZY = {
    "summarize": "mdnex.metrics.aggregate",
    "paired_bootstrap": "mdnex.metrics.aggregate",
    "EpisodeOutcome": "mdnex.metrics.outcome",
    "Infraction": "mdnex.metrics.outcome",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mdnex.metrics' has no attribute {name!r}")
