"""The real BDD-X annotation CSV (MDNEX_REALDATA/bddx): annotation-only conversion, every defect reported."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import oracle_missing

from mdnex.cli import main
from mdnex.converters.bddx.annotations import read_annotations, read_splits
from mdnex.converters.bddx.convert import ANNOTATIONS_TABLE


@pytest.fixture(scope="module")
def bddx(realdata):
    d = realdata / "bddx"
    if not (d / "BDD-X-Annotations_v1.csv").exists():
        oracle_missing("BDD-X annotation CSV not present")
    return d


def test_real_csv_parses_with_its_known_defects(bddx):
    a = read_annotations(bddx / "BDD-X-Annotations_v1.csv")
    assert a.rows == 12997 and a.empty_rows == 5998 and len(a.clips) == 6999
    # 9 actions end before they start; 24 actions have some cells empty, 2 of them with the time 'X'
    assert a.defect_counts() == {"cells_empty": 22, "time_not_numeric": 2, "end_before_start": 9}
    assert a.n_actions == 26512
    first = a.clips[0]
    assert first.video_id == "06d501fd-a9ffc960" and first.line == 2
    assert [(x.start_s, x.end_s) for x in first.actions][:2] == [(0.0, 11.0), (12.0, 19.0)]
    assert first.actions[0].action == "The car accelerates"
    sp = read_splits(bddx)
    assert len(sp) == 5986 and sp["06d501fd-a9ffc960"] == "train"


def test_real_csv_converts_annotation_only_with_each_defect_named(bddx, tmp_path):
    out = tmp_path / "ds"
    r = CliRunner().invoke(main, ["convert", "bddx", "--annotations", str(bddx / "BDD-X-Annotations_v1.csv"),
                                  "--splits", str(bddx), "--out", str(out), "-q"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    warns = [ln for ln in r.output.splitlines() if ln.startswith("warning: ")]
    assert len(warns) == 33
    assert "warning: BDD-X-Annotations_v1.csv: line 1154, column Answer.2end: end 22 s is before start 24 s: " \
           "action skipped" in warns
    assert any("line 4172, column Answer.1start: time 'X' is not a number" in w for w in warns)
    assert "6999 annotation-only" in r.output and "(5998 empty)" in r.output and "Traceback" not in r.output
    m = json.loads((out / "mdnex.json").read_text())
    assert m["counts"]["episodes"] == 0 and m["bddx"]["annotation_only_records"] == 6999
    ann = pq.read_table(out / ANNOTATIONS_TABLE).to_pandas()
    assert len(ann) == 26512 and set(ann["status"]) == {"annotation_only"}
    # clips with at least one valid action, by the split their video is listed in
    assert ann.groupby("split")["record_id"].nunique().to_dict() == {"test": 698, "train": 5588,
                                                                      "unassigned": 12, "val": 698}
