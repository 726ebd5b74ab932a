"""Leaderboard: tables with tie-banded ranks, the reported-results registry, the HTML
report, the ``mdnex reproduce`` pipeline and the ablation suite.

Installed as ``mdnex.leaderboard`` (the folder is mapped in pyproject.toml).
"""

# pyproject.toml maps this folder to mdnex.leaderboard; importing it by its bare folder name (possible
# from the repository root) would load a second copy of every module.
if __name__ != "mdnex.leaderboard":
    raise ImportError(f"import the leaderboard/ folder as mdnex.leaderboard, not as {__name__}")


from mdnex.leaderboard.ranking import PairedDiff, Ranking, paired_mean_diff, rank_models
from mdnex.leaderboard.reported import ReportedResult, load_reported
from mdnex.leaderboard.results import ModelResult, group_compatible, load_result, load_results
from mdnex.leaderboard.tables import Table, build_tables, render

__all__ = ["PairedDiff", "Ranking", "paired_mean_diff", "rank_models", "ReportedResult", "load_reported",
           "ModelResult", "group_compatible", "load_result", "load_results", "Table", "build_tables", "render"]
