"""Leaderboard: tables with tie-banded ranks, the reported-results registry, the HTML
report, the ``mdnex reproduce`` pipeline and the ablation suite."""

from mdnex.leaderboard.ranking import PairedDiff, Ranking, paired_bootstrap, rank_models
from mdnex.leaderboard.reported import ReportedResult, load_reported
from mdnex.leaderboard.results import ModelResult, group_compatible, load_result, load_results
from mdnex.leaderboard.tables import Table, build_tables, render

__all__ = ["PairedDiff", "Ranking", "paired_bootstrap", "rank_models", "ReportedResult", "load_reported",
           "ModelResult", "group_compatible", "load_result", "load_results", "Table", "build_tables", "render"]
