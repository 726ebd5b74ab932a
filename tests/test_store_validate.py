"""``mdnex validate`` catches each corruption kind with one line naming the file."""

from __future__ import annotations

import json
import shutil

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from episode_factory import write_dataset

from mdnex import paths
from mdnex.cli import main
from mdnex.io.validate import validate_dataset


@pytest.fixture
def ds(tmp_path):
    return write_dataset(tmp_path / "ds", 2, n_frames=40)


def _frames(ds):
    return paths.table_path(ds, "ep-0001", "frames")


def corrupt_missing_table(ds):
    _frames(ds).unlink()
    return "missing file"


def corrupt_truncated_table(ds):
    p = _frames(ds)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return "unreadable Parquet"


def corrupt_schema(ds):
    p = _frames(ds)
    t = pq.read_table(p)
    t = t.set_column(t.schema.get_field_index("x_m"), "x_m", t.column("x_m").cast(pa.float32()))
    pq.write_table(t, p)
    return "schema mismatch"


def corrupt_content(ds):
    p = _frames(ds)
    t = pq.read_table(p)
    x = t.column("x_m").to_pylist()
    x[5] += 1.0
    pq.write_table(t.set_column(t.schema.get_field_index("x_m"), "x_m", pa.array(x)), p)
    return "fingerprint mismatch"


def corrupt_jpeg(ds):
    p = paths.table_path(ds, "ep-0001", "camera")
    t = pq.read_table(p)
    blobs = t.column("jpeg").to_pylist()
    blobs[0] = b"\xff\xd8 not a jpeg"
    pq.write_table(t.set_column(t.schema.get_field_index("jpeg"), "jpeg", pa.array(blobs, pa.binary())), p)
    return "does not decode"


def corrupt_bev(ds):
    p = paths.table_path(ds, "ep-0001", "bev")
    t = pq.read_table(p)
    blobs = t.column("bev").to_pylist()
    blobs[2] = blobs[2][:-10]
    pq.write_table(t.set_column(t.schema.get_field_index("bev"), "bev", pa.array(blobs, pa.binary())), p)
    return "payload bytes"


def corrupt_missing_episode(ds):
    shutil.rmtree(paths.episode_dir(ds, "ep-0001"))
    return "folder missing"


def corrupt_manifest(ds):
    (ds / paths.MANIFEST).write_text("{ not json")
    return "broken JSON"


def corrupt_region(ds):
    (paths.episode_dir(ds, "ep-0001") / paths.REGION_RASTER).write_bytes(b"PK\x03\x04garbage")
    return "region raster"


@pytest.mark.parametrize("corrupt", [corrupt_missing_table, corrupt_truncated_table, corrupt_schema,
                                     corrupt_content, corrupt_jpeg, corrupt_bev, corrupt_missing_episode,
                                     corrupt_manifest, corrupt_region])
def test_validate_catches(ds, corrupt):
    assert validate_dataset(ds) == []
    expected = corrupt(ds)
    problems = validate_dataset(ds)
    assert problems, "corruption went unnoticed"
    assert any(expected in p for p in problems), problems
    assert all("\n" not in p for p in problems)
    r = CliRunner().invoke(main, ["validate", "-q", str(ds)])
    assert r.exit_code == 1 and "Traceback" not in r.output


def test_info_json_and_clean_validate(ds):
    r = CliRunner().invoke(main, ["info", str(ds), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    for key in ("format_version", "fingerprint", "episodes", "frames", "agents", "sources", "splits",
                "map_layers", "has_camera", "has_can", "has_traffic_lights"):
        assert key in d
    assert d["episodes"] == 2 and d["frames"] == 80 and d["sources"] == {"nuscenes": 2}
    assert d["map_layers"] == {"drivable_area": 2, "lane_centerline": 2} and d["has_camera"] == 2
    r = CliRunner().invoke(main, ["validate", str(ds)])
    assert r.exit_code == 0 and "ok" in r.output


def test_cli_bad_input_is_one_line(tmp_path):
    r = CliRunner().invoke(main, ["info", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "Traceback" not in r.output


def _set_manifest(ds, **counts):
    m = json.loads((ds / paths.MANIFEST).read_text())
    m["counts"].update(counts)
    (ds / paths.MANIFEST).write_text(json.dumps(m))


@pytest.mark.chaos
def test_failed_ledger_items_are_a_problem(ds):
    _set_manifest(ds, failed_items=2)
    problems = validate_dataset(ds)
    assert len(problems) == 1 and "2 conversion item(s) failed" in problems[0]
    r = CliRunner().invoke(main, ["validate", str(ds), "-q"])
    assert r.exit_code == 1


@pytest.mark.chaos
def test_an_empty_dataset_is_a_problem(ds):
    table = pq.read_table(ds / paths.EPISODES_TABLE)
    pq.write_table(table.slice(0, 0), ds / paths.EPISODES_TABLE)
    problems = validate_dataset(ds)
    assert any("no episodes" in p for p in problems)


@pytest.mark.chaos
@pytest.mark.parametrize("command", ["validate", "subset", "export-mcap", "evaluate"])
def test_a_tampered_episode_id_is_one_line(ds, tmp_path, command):
    table = pq.read_table(ds / paths.EPISODES_TABLE)
    ids = table.column("episode_id").to_pylist()
    ids[0] = "../../x"
    table = table.set_column(table.schema.get_field_index("episode_id"), "episode_id", pa.array(ids))
    pq.write_table(table, ds / paths.EPISODES_TABLE)
    argv = {"validate": ["validate", str(ds), "-q"],
            "subset": ["subset", "--from", str(ds), "--to", str(tmp_path / "sub")],
            "export-mcap": ["export-mcap", str(ds), "--episode", "ep-0001", "--out", str(tmp_path / "e.mcap")],
            "evaluate": ["evaluate", str(ds), "--model", "expert", "--split", "all", "--out",
                         str(tmp_path / "ev"), "-q"]}[command]
    r = CliRunner().invoke(main, argv)
    assert r.exit_code != 0
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit)
    assert "unsafe id" in r.output and "../../x" in r.output


@pytest.mark.chaos
def test_evaluate_refuses_a_bit_flipped_episode_and_scores_the_rest(ds, tmp_path):
    import numpy as np

    from mdnex.eval import EvalConfig, evaluate

    p = _frames(ds)
    t = pq.read_table(p)
    x = t.column("x_m").to_numpy().copy()
    x[10] = np.nextafter(x[10], np.inf)      # one bit of one value
    pq.write_table(t.set_column(t.schema.get_field_index("x_m"), "x_m", pa.array(x)), p)
    s = evaluate(ds, "expert", tmp_path / "ev", EvalConfig(split="all", quiet=True))
    errors = s["not_evaluated"]["errors"]
    assert list(errors) == ["ep-0001"] and "fingerprint mismatch" in errors["ep-0001"]
    assert s["episodes"] == 1
