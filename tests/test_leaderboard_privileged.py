"""Privileged (oracle) models: their own section in every table format, never ranked."""

from __future__ import annotations

import csv
import io
import json
import re

import numpy as np
import pytest
from test_leaderboard_fixtures import make_result

from mdnex.errors import MdnexError
from mdnex.leaderboard.results import load_result, load_results
from mdnex.leaderboard.tables import build_tables, latex_escape, render

N = 60
ORACLE = {"model": {"name": "expert", "privileged": True}}
PRIVILEGED_HEADING = "Privileged (oracle) — not ranked"


def _ranked_three(tmp_path):
    """a and b tie (b has two fewer successes), c is clearly worse; all below a perfect oracle."""
    rng = np.random.default_rng(0)
    a = rng.random(N) < 0.7
    b = a.copy()
    b[np.flatnonzero(b)[:2]] = False
    c = rng.random(N) < 0.2
    return [make_result(tmp_path, "a", a), make_result(tmp_path, "b", b), make_result(tmp_path, "c", c)]


def _with_oracle(tmp_path, n_oracle: int = 40):
    """The three ranked models plus a perfect ``expert`` that evaluated only ``n_oracle`` episodes."""
    oracle = make_result(tmp_path, "expert", np.ones(n_oracle, bool), extra=ORACLE)
    return load_results(_ranked_three(tmp_path) + [oracle])


def _measured_ranks(t) -> dict[str, int | None]:
    return {r["model"]: r["rank"] for r in t.records if r["kind"].startswith("measured")}


def test_privileged_accessor(tmp_path):
    assert load_result(make_result(tmp_path, "old", [1, 0])).privileged is False  # results without the flag
    assert load_result(make_result(tmp_path, "expert", [1, 1], extra=ORACLE)).privileged is True
    flat = make_result(tmp_path, "flat", [1, 1], extra={"privileged": True})  # the summary's top-level copy
    assert load_result(flat).privileged is True
    plain = make_result(tmp_path, "plain", [1, 0], extra={"model": {"name": "plain", "privileged": False}})
    assert load_result(plain).privileged is False
    bad = make_result(tmp_path, "bad", [1, 0], extra={"model": {"name": "bad", "privileged": "yes"}})
    with pytest.raises(MdnexError, match="privileged must be true or false"):
        load_result(bad)


@pytest.mark.parametrize("kind", ["sota", "full"])
def test_ranks_ignore_the_oracle(tmp_path, kind):
    (alone,) = build_tables(load_results(_ranked_three(tmp_path / "alone")), kind)
    (t,) = build_tables(_with_oracle(tmp_path / "with"), kind)
    ranks = _measured_ranks(t)
    assert ranks.pop("expert") is None
    assert ranks == _measured_ranks(alone) == {"a": 1, "b": 1, "c": 3}
    # the oracle's 40 episodes do not shrink the ranked models' common episodes
    assert any(f"over {N} common episodes" in n for n in t.notes)
    assert any("privileged" in n for n in t.notes)
    rows = {r["model"]: r for r in t.records}
    assert rows["expert"]["privileged"] is True and rows["expert"]["sr"] == 1.0
    assert all(rows[m]["privileged"] is False for m in "abc")
    # the privileged rows close the table, after the ranked (and reported) rows
    assert t.records[-1]["model"] == "expert"
    assert [h for h, _ in t.sections()] == [None, PRIVILEGED_HEADING]
    assert [t.records[i]["model"] for i in t.sections()[1][1]] == ["expert"]


def test_reported_rows_stay_in_the_main_section(tmp_path):
    (t,) = build_tables(_with_oracle(tmp_path), "sota")
    main = [t.records[i] for i in t.sections()[0][1]]
    assert [r["kind"] for r in main] == ["measured"] * 3 + ["reported"] * 3
    assert all(r["rank"] is None and r["privileged"] is False for r in main if r["kind"] == "reported")


def test_markdown_section(tmp_path):
    (t,) = build_tables(_with_oracle(tmp_path), "sota")
    md = render([t], "md")
    head = f"#### {PRIVILEGED_HEADING}"
    assert md.count(head) == 1
    ranked, oracle = md.split(head)
    assert "| 1= | a | measured |" in ranked and "| 3 | c | measured |" in ranked and "expert" not in ranked
    assert "| — | expert | measured | 100.0" in oracle and "| Rank | Model |" in oracle
    assert "| — | PhysNav-DG | reported | 80.0 |" in ranked


def test_csv_section(tmp_path):
    (t,) = build_tables(_with_oracle(tmp_path), "full")
    rows = list(csv.DictReader(io.StringIO(render([t], "csv"))))
    assert [(r["model"], r["section"], r["rank"]) for r in rows] == [
        ("a", "main", "1"), ("b", "main", "1"), ("c", "main", "3"), ("expert", "privileged", "")]
    assert rows[-1]["privileged"] == "True" and rows[0]["privileged"] == "False"


def test_json_marks_every_row(tmp_path):
    tables = build_tables(_with_oracle(tmp_path), "sota") + build_tables(_with_oracle(tmp_path / "f"), "full")
    js = json.loads(render(tables, "json"))
    for table in js:
        assert all(isinstance(r["privileged"], bool) for r in table["rows"])
        priv = [r for r in table["rows"] if r["privileged"]]
        assert [r["model"] for r in priv] == ["expert"] and priv[0]["rank"] is None
        assert sorted(r["rank"] for r in table["rows"] if r["rank"] is not None) == [1, 1, 3]


def test_html_section(tmp_path):
    (t,) = build_tables(_with_oracle(tmp_path), "sota")
    h = render([t], "html")
    opening = (f'<tbody class="privileged"><tr class="section"><th colspan="{len(t.columns)}">'
               f"{PRIVILEGED_HEADING}</th></tr>")
    assert h.count(opening) == 1, h
    ranked, oracle = h.split(opening)
    assert ">expert<" not in ranked and '<tr class="reported">' in ranked
    assert re.search(r'<tr class="privileged"><td>—</td><td>expert</td>', oracle)
    assert oracle.count("<tr") == 1  # after the heading row: the expert's row only


def test_latex_section(tmp_path):
    (t,) = build_tables(_with_oracle(tmp_path), "sota")
    tex = render([t], "latex")
    head = rf"\multicolumn{{{len(t.columns)}}}{{l}}{{\textit{{{latex_escape(PRIVILEGED_HEADING)}}}}} \\"
    assert tex.count(head) == 1
    ranked, oracle = tex.split(head)
    assert "expert" not in ranked and r"1= & a & measured" in ranked
    assert r"-- & expert & measured & 100.0" in oracle


def test_only_oracles_are_not_ranked(tmp_path):
    rs = load_results([make_result(tmp_path, "expert", [1, 1, 0, 1], extra=ORACLE)])
    (t,) = build_tables(rs, "full")
    assert [r["rank"] for r in t.records] == [None]
    assert [h for h, _ in t.sections()] == [PRIVILEGED_HEADING]
    assert "no non-privileged closed-loop run to rank" in t.notes
    md = render([t], "md")
    assert f"#### {PRIVILEGED_HEADING}" in md and "| — | expert |" in md


def test_report_shows_the_oracle_section(tmp_path):
    from mdnex.leaderboard.report import write_report

    paths = write_report(_with_oracle(tmp_path / "res"), tmp_path / "report")
    index = paths.index.read_text()
    # sota, all metrics and per source: each has its privileged section
    assert index.count('<tbody class="privileged">') == 3
