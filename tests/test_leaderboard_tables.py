"""Leaderboard tables, tie-banded ranks, the reported registry and the CLI."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest
from click.testing import CliRunner
from test_leaderboard_fixtures import RULES_HASH, make_result

from mdnex.errors import MdnexError
from mdnex.leaderboard.ranking import paired_mean_diff, rank_models
from mdnex.leaderboard.reported import load_reported
from mdnex.leaderboard.results import load_result, load_results
from mdnex.leaderboard.tables import build_tables, latex_escape, render

N = 60


def _three(tmp_path, **kw):
    rng = np.random.default_rng(0)
    strong = rng.random(N) < 0.95
    close = strong.copy()
    close[np.flatnonzero(close)[:2]] = False          # two fewer successes: not significant
    weak = rng.random(N) < 0.3
    return [make_result(tmp_path, "strong", strong, **kw), make_result(tmp_path, "close", close, **kw),
            make_result(tmp_path, "weak", weak, **kw)]


def test_paired_bootstrap_detects_difference_and_tie():
    a = np.r_[np.ones(45), np.zeros(5)]
    b = np.r_[np.ones(20), np.zeros(30)]
    d = paired_mean_diff(a, b)
    assert d.delta == pytest.approx(0.5) and d.ci95[0] > 0.2 and d.significant
    tie = paired_mean_diff(a, np.r_[np.ones(44), np.zeros(6)])
    assert tie.ci95[0] <= 0.0 <= tie.ci95[1] and not tie.significant


def test_cluster_bootstrap_is_wider_than_episode_bootstrap():
    # all episodes of a log agree: clustering shrinks the effective sample, widening the CI
    a = np.repeat(np.r_[np.ones(6), np.zeros(4)], 10).astype(float)
    b = np.zeros_like(a)
    logs = np.repeat(np.arange(10), 10)
    w_ep = np.diff(paired_mean_diff(a, b).ci95)[0]
    w_cl = np.diff(paired_mean_diff(a, b, logs).ci95)[0]
    assert w_cl > 2 * w_ep


def test_rank_bands(tmp_path):
    rs = load_results(_three(tmp_path))
    rk = rank_models([r.label for r in rs], [r.outcomes for r in rs])
    assert rk.rank == (1, 1, 3)
    assert rk.rank_label(0) == "1=" and rk.rank_label(2) == "3"
    assert rk.better[0][2] and rk.better[1][2] and not rk.better[0][1]


def test_sota_table_has_measured_and_reported_rows(tmp_path):
    rs = load_results(_three(tmp_path))
    (t,) = build_tables(rs, "sota")
    kinds = [r["kind"] for r in t.records]
    assert kinds.count("measured") == 3 and kinds.count("reported") == 3
    models = [r["model"] for r in t.records]
    assert models[:2] == ["strong", "close"] and models[2] == "weak"
    rep = {r["model"]: r for r in t.records if r["kind"] == "reported"}
    assert rep["PhysNav-DG"]["sr"] == 0.80 and rep["PhysNav-DG"]["spl"] == 0.55
    assert rep["PhysNav-DG"]["collision_rate"] == 0.026
    assert rep["XYZ-Drive"]["sr"] == 0.95 and rep["NovaDrive"]["collision_rate"] == 0.012
    assert all(r["rules_version"] is None and r["rank"] is None for r in rep.values())
    assert all(r["dataset_fingerprint"] == "f" * 64 for r in t.records if r["kind"] == "measured")
    md = render([t], "md")
    assert "| 1= | strong | measured |" in md and "| — | PhysNav-DG | reported | 80.0 |" in md
    assert f"1.0.0 ({RULES_HASH[:8]})" in md and "ffffffffffff" in md


def test_mixed_rules_and_datasets_are_separated_or_refused(tmp_path):
    a = make_result(tmp_path / "a", "m1", [1, 0, 1, 1])
    b = make_result(tmp_path / "b", "m2", [1, 1, 1, 1], rules_hash="b" * 64)
    c = make_result(tmp_path / "c", "m3", [1, 1, 0, 1], fingerprint="e" * 64)
    rs = load_results([a, b, c])
    tables = build_tables(rs, "sota")
    assert len(tables) == 3
    assert {tuple(r["model"] for r in t.records if r["kind"] == "measured") for t in tables} == \
        {("m1",), ("m2",), ("m3",)}
    with pytest.raises(MdnexError, match="different rules, datasets or agent modes"):
        build_tables(rs, "full", refuse_mixed=True)


def test_full_table_extras(tmp_path):
    extra = {"open_loop": {"steer_mae_rad": 0.02, "l2_2s_m": 0.7}, "explanation": {"consistency": 0.6},
             "latency": {"mean_ms": 12.5, "p95_ms": 20.0}, "parameter_count": 307753}
    p = make_result(tmp_path, "xyz", [1, 1, 0, 1], collision=[0, 0, 1, 0], extra=extra)
    q = make_result(tmp_path, "pp", [1, 0, 0, 1])
    (t,) = build_tables(load_results([p, q]), "full")
    for col in ("OFF_ROUTE rate", "CONTACT rate", "open_loop.l2_2s_m", "explanation.consistency",
                "latency.mean_ms", "parameter_count"):
        assert col in t.columns, col
    row = dict(zip(t.columns, t.cells[0]))
    assert row["Model"] == "xyz" and row["parameter_count"] == "307,753" and row["CONTACT rate"] == "0.250"
    row2 = dict(zip(t.columns, t.cells[1]))
    assert row2["open_loop.l2_2s_m"] == "—"
    rows = list(csv.DictReader(io.StringIO(render([t], "csv"))))
    assert rows[0]["latency.p95_ms"] == "20.0" and rows[1]["model"] == "pp"
    js = json.loads(render([t], "json"))
    assert js[0]["rows"][0]["open_loop.steer_mae_rad"] == 0.02


def test_ablation_table_measured_beside_reported(tmp_path):
    rng = np.random.default_rng(3)
    full = rng.random(40) < 0.9
    a3 = full & (rng.random(40) < 0.6)
    p1 = make_result(tmp_path, "full", full, ablation="Full")
    p2 = make_result(tmp_path, "a3", a3, ablation="A3")
    (t,) = build_tables(load_results([p1, p2]), "ablations")
    assert len(t.records) == 16
    by_id = {r["id"]: r for r in t.records}
    assert by_id["A3"]["sr_reported"] == 0.84 and by_id["A3"]["delta_sr_pp_reported"] == -11
    assert by_id["F2"]["delta_sr_pp_reported"] == -12 and by_id["E2"]["spl_reported"] == 0.79
    assert by_id["A3"]["sr_measured"] == pytest.approx(a3.mean())
    assert by_id["A3"]["delta_sr_pp_measured"] == pytest.approx(100 * (a3.mean() - full.mean()))
    assert by_id["C1"]["sr_measured"] is None
    tex = render([t], "latex")
    assert r"\begin{tabular}" in tex and r"$\Delta$SR" in tex


def test_registry_has_citations():
    sota = load_reported("sota")
    assert {r.id for r in sota} == {"physnav-dg", "xyz-drive", "novadrive"}
    assert all(r.citation.arxiv in ("2507.23064", "2507.23042") for r in sota)
    abl = load_reported("ablations")
    assert [r.id for r in abl][:4] == ["Full", "A1", "A2", "A3"] and len(abl) == 16
    assert sum(r.delta_sr_pp or 0 for r in abl) == -74


def test_bad_inputs_raise_one_line_errors(tmp_path):
    with pytest.raises(MdnexError, match="no summary.json"):
        load_result(tmp_path)
    p = make_result(tmp_path, "m", [1, 0])
    (p / "summary.json").write_text("{broken")
    with pytest.raises(MdnexError, match="invalid JSON"):
        load_result(p)
    p = make_result(tmp_path, "n", [1, 0])
    s = json.loads((p / "summary.json").read_text())
    s["sr"] = float("nan")
    (p / "summary.json").write_text(json.dumps(s))
    with pytest.raises(MdnexError, match="sr must be a number"):
        load_result(p)
    assert latex_escape("50% a_b & c") == r"50\% a\_b \& c"


def test_cli_leaderboard(tmp_path):
    from mdnex.cli import main

    dirs = [str(p) for p in _three(tmp_path)]
    res = CliRunner().invoke(main, ["leaderboard", *dirs, "--format", "md"])
    assert res.exit_code == 0, res.output
    assert "PhysNav-DG" in res.output and "reported" in res.output
    out = tmp_path / "lb.html"
    res = CliRunner().invoke(main, ["leaderboard", *dirs, "--table", "full", "--format", "html", "--out", str(out)])
    assert res.exit_code == 0 and "<table" in out.read_text()
    res = CliRunner().invoke(main, ["leaderboard", str(tmp_path / "nope")])
    assert res.exit_code != 0 and "Traceback" not in res.output
    assert len([ln for ln in res.output.strip().splitlines() if ln.startswith("error:")]) == 1


def _evaluator_run(out, successes, rules_hash="x" * 64, model="m"):
    import pandas as pd

    import mdnex.eval.results as res_mod
    import mdnex.metrics.outcome as out_mod

    for i, ok in enumerate(successes):
        infr = () if ok else (out_mod.Infraction("OFF_ROAD", 31, 3.1, "major"),
                              out_mod.Infraction("CONTACT", 12, 1.2, "minor", agent_id="car7", agent_class="vehicle"))
        oc = out_mod.EpisodeOutcome(
            episode_id=f"e{i}", log_id=f"log-{i // 2}", source="waymo", tags=("day",), success=ok,
            spl=0.9 if ok else 0.0,
            goal_reached=ok, termination="goal" if ok else "off_road", termination_step=40 if ok else 31,
            termination_time_s=4.0 if ok else 3.1, path_length_m=30.0, optimal_length_m=29.0, progress_ratio=1.0,
            infractions=infr, stale_share=0.0, queries=40, log_inconsistent=0, trajectory=np.zeros((41, 4)))
        steps = pd.DataFrame({"step": np.arange(3), "frame_index": np.arange(3), "x_m": np.arange(3.0),
                              "y_m": np.zeros(3), "yaw_rad": np.zeros(3), "explanation": ["go", None, "stop"]})
        res_mod.write_result(out, res_mod.EpisodeResult(f"e{i}", "closed-loop", oc, steps), {"model": model})
    (out / "summary.json").write_text(json.dumps({
        "sr": float(np.mean(successes)), "spl": 0.45, "collision_rate": 0.5, "rules_version": "1.0.0",
        "rules_hash": rules_hash, "dataset_fingerprint": "d" * 64, "model": {"name": model, "config_hash": "c"},
        "episodes": len(successes)}))
    return out


def test_reads_the_evaluators_episode_records(tmp_path):
    """Per-episode files written by the evaluator's own writer load with success, SPL and infractions."""
    import pandas as pd

    r = load_result(_evaluator_run(tmp_path / "run", [True, False]))
    assert r.model == "m"
    o = r.outcomes.set_index("episode_id")
    assert o.loc["e0", "success"] and not o.loc["e1", "success"]
    assert o.loc["e1", "spl"] == 0.0 and o.loc["e1", "log_id"] == "log-0" and o.loc["e1", "source"] == "waymo"
    assert o.loc["e1", "infractions"] == ["OFF_ROAD", "CONTACT"] and o.loc["e1", "termination"] == "off_road"
    ex = r.trajectory("e1")["explanation"]
    assert ex.iloc[0] == "go" and ex.iloc[2] == "stop" and pd.isna(ex.iloc[1])


def test_ranks_use_the_benchmarks_paired_bootstrap(tmp_path):
    from mdnex.leaderboard.ranking import metrics_paired
    from mdnex.metrics.rules import load_rules

    h = load_rules().hash
    rng = np.random.default_rng(5)
    a = list(rng.random(40) < 0.9)
    b = list(rng.random(40) < 0.4)
    ra, rb = load_results([_evaluator_run(tmp_path / "a", a, h, "a"), _evaluator_run(tmp_path / "b", b, h, "b")])
    d = metrics_paired(ra, rb)
    assert d is not None and d.n_episodes == 40
    assert d.delta == pytest.approx(np.mean(a) - np.mean(b)) and d.ci95[0] > 0
    # runs that share no episode, or were scored under other rules, fall back to the local bootstrap
    assert metrics_paired(ra, load_result(make_result(tmp_path / "c", "c", a, rules_hash=h))) is None
    assert metrics_paired(ra, load_result(make_result(tmp_path / "d", "d", a))) is None
    (t,) = build_tables([ra, rb], "sota")
    assert [r["rank"] for r in t.records if r["kind"] == "measured"] == [1, 2]


def test_open_loop_runs_merge_into_their_closed_loop_row(tmp_path):
    closed = make_result(tmp_path / "c", "xyz", [1, 1, 0, 1], extra={"model": {"name": "xyz", "config_hash": "h1"}})
    ol = tmp_path / "ol"
    (ol / "episodes").mkdir(parents=True)
    base = {"rules_version": "1.0.0", "rules_hash": RULES_HASH, "dataset_fingerprint": "f" * 64, "mode": "open-loop",
            "episodes": 4, "open_loop": {"steer_mae_rad": 0.031, "l2_2s_m_uniad": 0.8}}
    (ol / "summary.json").write_text(json.dumps({**base, "model": {"name": "xyz", "config_hash": "h1"}}))
    other = tmp_path / "ol2"
    (other / "episodes").mkdir(parents=True)
    (other / "summary.json").write_text(json.dumps({**base, "model": {"name": "solo", "config_hash": "h9"}}))
    rs = load_results([closed, ol, other])
    assert [r.label for r in rs] == ["xyz", "solo"]
    (full,) = build_tables(rs, "full")
    rows = {r["model"]: r for r in full.records}
    assert rows["xyz"]["open_loop.steer_mae_rad"] == 0.031 and rows["xyz"]["rank"] == 1
    assert rows["solo"]["sr"] is None and rows["solo"]["kind"] == "measured (open-loop)"
    assert rows["solo"]["open_loop.l2_2s_m_uniad"] == 0.8
    (sota,) = build_tables(rs, "sota")
    assert [r["model"] for r in sota.records if r["kind"] == "measured"] == ["xyz"]


def test_explanation_table_lists_open_loop_runs_that_explained(tmp_path):
    from mdnex.leaderboard.tables import explanation_table

    base = {"rules_version": "1.0.0", "rules_hash": RULES_HASH, "dataset_fingerprint": "b" * 64, "mode": "open-loop",
            "episodes": 6, "episodes_ok": 6, "split": "test"}
    runs = []
    for name, expl in (("xyz", {"steps": 486, "n_with_reference": 480, "bleu4": 0.21, "rouge_l": 0.5,
                                "cider_lite": float("nan"), "consistency": 0.75}),
                       ("quiet", {"queries": 486, "with_explanation": 0})):
        d = tmp_path / name
        (d / "episodes").mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps({**base, "model": {"name": name}, "explanations": expl}))
        runs.append(d)
    (t,) = explanation_table(load_results(runs))
    assert [r["model"] for r in t.records] == ["xyz"]           # a run without explanations has no row
    row = dict(zip(t.columns, t.cells[0]))
    assert (row["Split"], row["Episodes"], row["Explained steps"], row["With reference"]) == ("test", "6", "486", "480")
    assert (row["BLEU-4"], row["Consistency"], row["CIDEr-lite"]) == ("0.210", "0.750", "—")
    assert t.records[0]["cider_lite"] is None and "| xyz |" in render([t], "md")
    assert explanation_table(load_results(runs[1:])) == []
