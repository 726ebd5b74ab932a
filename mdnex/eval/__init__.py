"""The evaluator: closed-loop and open-loop evaluation of model plugins, and submission scoring.

``evaluate(dataset, model, out, EvalConfig(...))`` runs ``mdnex evaluate``; ``score_submission`` runs
``mdnex score``. Results folders are described in :mod:`mdnex.eval.results`.
"""

from mdnex.eval.config import MODES, EvalConfig
from mdnex.eval.runner import evaluate
from mdnex.eval.submission import score_submission

__all__ = ["MODES", "EvalConfig", "evaluate", "score_submission"]
