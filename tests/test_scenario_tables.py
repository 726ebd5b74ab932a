"""Per-scenario results: aggregation, the leaderboard table (agent modes kept apart), the report's filter."""

from __future__ import annotations

import csv
import dataclasses
import io
import re

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from test_leaderboard_fixtures import FINGERPRINT, make_result

from mdnex import constants as C
from mdnex.cli import main
from mdnex.leaderboard.results import load_results
from mdnex.leaderboard.scenarios import ALL, INTERACTIVE, scenario_metrics, scenario_summary_tables, scenario_tables
from mdnex.leaderboard.tables import render
from mdnex.metrics.bootstrap import BootstrapSettings, cluster_bootstrap

IDS = [f"ep{i:03d}" for i in range(10)]
LOGS = ["log0", "log0", "log1", "log2", "log2", "log3", "log4", "log5", "log6", "log6"]
SCEN = ["lead_brake", "lead_brake", "lead_brake", "cut_in", "cut_in", "nominal", "nominal", "nominal",
        "unlabelled", "unlabelled"]
SUCCESS = [1, 0, 1, 1, 1, 0, 1, 1, 0, 1]
COLLISION = [0, 1, 0, 0, 0, 0, 0, 1, 0, 0]
EPISODES = pd.DataFrame({"episode_id": IDS, "scenario": SCEN, "log_id": LOGS})
ORACLE = {"model": {"name": "expert", "privileged": True}, "privileged": True}


def _rows(r, episodes=EPISODES):
    return {row.scenario: row for row in scenario_metrics(r, episodes)}


def test_per_scenario_rows_on_a_hand_made_run(tmp_path):
    (r,) = load_results([make_result(tmp_path, "m", SUCCESS, collision=COLLISION, logs=LOGS, episode_ids=IDS)])
    rows = scenario_metrics(r, EPISODES)
    names = [row.scenario for row in rows]
    assert names == [*C.SCENARIO_TYPES, INTERACTIVE, C.SCENARIO_NOMINAL, C.SCENARIO_UNLABELLED, ALL]
    by = {row.scenario: row for row in rows}
    # a type without episodes is listed, empty
    empty = by["ped_crosswalk"]
    assert empty.episodes == 0 and set(empty.values.values()) == {None} and set(empty.ci95.values()) == {None}
    lb = by["lead_brake"]
    assert lb.episodes == 3 and lb.values["sr"] == pytest.approx(2 / 3)
    assert lb.values["spl"] == pytest.approx(0.8 * 2 / 3) and lb.values["collision_rate"] == pytest.approx(1 / 3)
    # interactive pools the interactive types only (not nominal, not unlabelled)
    it = by[INTERACTIVE]
    assert it.episodes == 5 and it.values["sr"] == pytest.approx(4 / 5) and it.aggregate
    assert by["nominal"].episodes == 3 and by["nominal"].values["sr"] == pytest.approx(2 / 3)
    assert by["unlabelled"].episodes == 2 and by["unlabelled"].values["sr"] == pytest.approx(0.5)
    assert by[ALL].episodes == 10 and by[ALL].values["sr"] == pytest.approx(np.mean(SUCCESS))
    # CIs: the benchmark's log-clustered bootstrap over the row's episodes (default rules: 10k, 95%, seed 0)
    sel = [i for i, s in enumerate(SCEN) if s in C.SCENARIO_TYPES]
    want = cluster_bootstrap({"sr": np.asarray(SUCCESS, float)[sel]}, [LOGS[i] for i in sel],
                             BootstrapSettings(10_000, 0.95, 0))
    assert it.ci95["sr"] == pytest.approx(tuple(want["sr"]))
    lo, hi = by[ALL].ci95["collision_rate"]
    assert lo <= by[ALL].values["collision_rate"] <= hi and hi > lo


def test_missing_labels_read_as_unlabelled(tmp_path):
    (r,) = load_results([make_result(tmp_path, "m", SUCCESS, logs=LOGS, episode_ids=IDS)])
    # an older table without the column, and episodes the table does not hold
    rows = _rows(r, EPISODES.drop(columns="scenario"))
    assert rows[C.SCENARIO_UNLABELLED].episodes == 10 and rows[INTERACTIVE].episodes == 0
    rows = _rows(r, EPISODES.iloc[:3])
    assert rows["lead_brake"].episodes == 3 and rows[C.SCENARIO_UNLABELLED].episodes == 7


def _modes(tmp_path):
    dirs = []
    for agents in ("log", "reactive"):
        extra = {"agents": agents}
        root = tmp_path / agents
        dirs += [make_result(root, "m1", SUCCESS, logs=LOGS, episode_ids=IDS, extra=extra),
                 make_result(root, "m2", SUCCESS[::-1], logs=LOGS, episode_ids=IDS, extra=extra),
                 make_result(root, "expert", [1] * 10, logs=LOGS, episode_ids=IDS, extra={**extra, **ORACLE})]
    return load_results(dirs)


def test_scenario_table_never_mixes_agent_modes(tmp_path):
    results = _modes(tmp_path)
    assert sorted(r.label for r in results) == ["expert", "expert", "m1", "m1", "m2", "m2"]  # names kept per mode
    tables = scenario_tables(results, {FINGERPRINT: EPISODES})
    assert len(tables) == 2
    for t, agents in zip(tables, ("log", "reactive")):
        assert {rec["agents"] for rec in t.records} == {agents} and f"{agents} agents" in t.title
        assert [rec["model"] for rec in t.records][-1] == "expert" and t.records[-1]["privileged"]
        assert len(t.records) == 3 * (len(C.SCENARIO_TYPES) + 4)
    md = render(tables, "md")
    assert "#### Privileged (oracle) — not ranked" in md and "| m1 | lead_brake | 3 |" in md
    compact = scenario_summary_tables(results, {FINGERPRINT: EPISODES})
    assert len(compact) == 2 and compact[0].columns[1] == "lead_brake (3)"
    assert not any(c.startswith("ped_crosswalk") for c in compact[0].columns)  # empty types: in a note
    assert any("ped_crosswalk" in n for n in compact[0].notes)
    assert {rec["agents"] for rec in compact[1].records} == {"reactive"}


def _write_dataset(root, scenarios):
    from episode_factory import make_episode

    from mdnex.io.writer import DatasetWriter

    w = DatasetWriter(root, command="test")
    for i, scen in enumerate(scenarios):
        ep = make_episode(f"ep-{i:04d}", n=60, seed=i)
        w.write_item(f"item-{i}", [dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, scenario=scen))])
    w.finalize()
    return root


@pytest.fixture
def labelled(tmp_path):
    from mdnex.io.reader import Dataset

    ds = _write_dataset(tmp_path / "ds", ["lead_brake", "lead_brake", "cut_in", "nominal", "red_light"])
    fp = Dataset(ds).fingerprint
    ids = [f"ep-{i:04d}" for i in range(5)]
    logs = [f"log-{i}" for i in range(5)]
    dirs = []
    for agents in ("log", "reactive"):
        dirs += [make_result(tmp_path / agents, "m1", [0, 0, 0, 0, 1], episode_ids=ids, logs=logs, fingerprint=fp,
                             extra={"agents": agents}),
                 make_result(tmp_path / agents, "m2", [1, 0, 1, 0, 1], episode_ids=ids, logs=logs, fingerprint=fp,
                             extra={"agents": agents})]
    return ds, dirs


def test_cli_scenario_table_csv_and_md(labelled, tmp_path):
    ds, dirs = labelled
    res = CliRunner().invoke(main, ["leaderboard", *map(str, dirs), "--table", "scenarios", "--data", str(ds),
                                    "--format", "csv"])
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(io.StringIO(res.output)))
    modes: dict[str, set] = {}
    for row in rows:
        modes.setdefault(row["table"], set()).add(row["agents"])
    assert len(modes) == 2 and all(len(m) == 1 for m in modes.values())
    lb = [row for row in rows if row["model"] == "m2" and row["scenario"] == "lead_brake" and row["agents"] == "log"]
    assert len(lb) == 1 and float(lb[0]["sr"]) == 0.5 and lb[0]["episodes"] == "2"
    assert {row["scenario"] for row in rows} == {*C.SCENARIO_TYPES, INTERACTIVE, "nominal", ALL}
    md = CliRunner().invoke(main, ["leaderboard", *map(str, dirs), "--table", "scenarios", "--data", str(ds)])
    assert md.exit_code == 0 and "reactive agents" in md.output and "| m1 | red_light | 1 | 100.0" in md.output
    bad = CliRunner().invoke(main, ["leaderboard", *map(str, dirs), "--table", "scenarios"])
    err = [ln for ln in bad.output.splitlines() if ln.startswith("error:")]
    assert bad.exit_code != 0 and len(err) == 1 and "--data" in err[0]


def test_report_has_scenario_table_and_filter(labelled, tmp_path):
    from mdnex.leaderboard.report import SCENARIO_FILTER_ID, write_report

    ds, dirs = labelled
    paths = write_report(load_results(dirs), tmp_path / "report", data=ds, max_failures_per_model=2)
    index = paths.index.read_text()
    assert "<h2>Per scenario</h2>" in index and "<td>lead_brake</td>" in index and "<td>interactive</td>" in index
    fail = paths.failures.read_text()
    select = re.search(rf"<select id='{SCENARIO_FILTER_ID}'>(.*?)</select>", fail).group(1)
    values = re.findall(r"<option value='([^']*)'", select)
    # the types of the shown failures, in table order; no type that has no failure
    assert values == ["", INTERACTIVE, "lead_brake", "cut_in", "nominal"]
    # m1 failed 4 episodes, 2 shown: taken from different scenario types (lead_brake, then cut_in)
    m1 = re.findall(r"<div class='fail' id='m1-(ep-\d+)' data-scenario='(\w+)'", fail)
    assert m1 == [("ep-0000", "lead_brake"), ("ep-0002", "cut_in")]
    # the two agent modes keep separate failure folders
    assert "id='m1-reactive-ep-0000'" in fail and (tmp_path / "report" / "failures" / "m1-reactive").is_dir()
    assert "m1 (reactive agents)" in fail
    assert "addEventListener('change'" in fail and "<script src" not in fail and "http" not in fail.lower()


def test_scenario_filter_hides_other_cards_in_chromium(labelled, tmp_path, chromium):
    import subprocess

    from mdnex.leaderboard.report import SCENARIO_FILTER_ID, write_report

    ds, dirs = labelled
    paths = write_report(load_results(dirs), tmp_path / "report", data=ds)
    page = paths.failures.read_text()
    pick = (f"<script>var s=document.getElementById('{SCENARIO_FILTER_ID}');s.value='cut_in';"
            "s.dispatchEvent(new Event('change'));</script>")
    probe = paths.failures.with_name("probe.html")
    probe.write_text(page.replace("</body>", pick + "</body>"))
    flags = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             f"--user-data-dir={tmp_path / 'chrome-profile'}"]
    dom = subprocess.run(flags + ["--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-500:]
    cards = re.findall(r'<div class="fail" id="[^"]+" data-scenario="(\w+)"[^>]*?(style="display: none;")?>',
                       dom.stdout)
    assert cards and {s for s, hidden in cards if not hidden} == {"cut_in"}
    assert sum(not hidden for _, hidden in cards) == 2  # m1 and m1 reactive failed the cut-in episode
    assert "2 shown" in dom.stdout


def test_evaluator_records_give_the_headline_values(tmp_path):
    """On the evaluator's outcome records the ``all`` row is ``summarize``'s headline, CIs included."""
    from test_leaderboard_tables import _evaluator_run

    from mdnex.metrics.aggregate import summarize
    from mdnex.metrics.rules import load_rules

    rules = load_rules()
    ok = list(np.random.default_rng(3).random(12) < 0.6)
    (r,) = load_results([_evaluator_run(tmp_path / "run", ok, rules.hash)])
    episodes = pd.DataFrame({"episode_id": [f"e{i}" for i in range(12)],
                             "scenario": ["cut_in", "nominal", "stop_sign"] * 4})
    rows = _rows(r, episodes)
    head = summarize(list(r.episode_outcomes.values()), rules, r.dataset_fingerprint, "m")
    for m in ("sr", "spl", "collision_rate"):
        assert rows[ALL].values[m] == pytest.approx(head[m])
        assert rows[ALL].ci95[m] == pytest.approx(tuple(head[f"{m}_ci95"]))
    # collision from the rules' counted infractions (OFF_ROAD and CONTACT on every failure)
    assert rows["cut_in"].values["collision_rate"] == pytest.approx(1 - np.mean(ok[0::3]))
    assert rows[INTERACTIVE].episodes == 8 and rows["nominal"].episodes == 4
