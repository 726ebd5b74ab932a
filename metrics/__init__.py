"""MD-NEX metric rules: SR, SPL, Collision Rate and the infractions behind them.

``summarize``, ``paired_bootstrap``, ``EpisodeOutcome`` and ``Infraction`` are importable
from here; they load on first use so that ``mdnex.metrics.rules`` stays light.
"""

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
