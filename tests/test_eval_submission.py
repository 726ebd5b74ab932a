"""``mdnex score``: open-loop scoring of a predictions Parquet, with one-line validation errors."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from test_eval_world import world_ds  # noqa: F401  (fixture)

import mdnex
from mdnex.cli import main
from mdnex.errors import MdnexError
from mdnex.eval import EvalConfig, evaluate, score_submission
from mdnex.eval.submission import write_submission


def expert_predictions(root) -> pd.DataFrame:
    ds = mdnex.open_dataset(root)
    parts = []
    for eid in ds.episode_ids("test"):
        f = ds.episode(eid).frames(["frame_index", "steer_rad", "speed_norm"])
        parts.append(pd.DataFrame({"episode_id": eid, "frame_index": f["frame_index"],
                                   "steering": f["steer_rad"], "speed_norm": f["speed_norm"],
                                   "explanation": "the car follows the road"}))
    return pd.concat(parts, ignore_index=True)


def test_expert_submission_scores_near_zero(world_ds, tmp_path):
    sub = tmp_path / "sub.parquet"
    write_submission(sub, expert_predictions(world_ds), mdnex.open_dataset(world_ds).fingerprint)
    r = CliRunner().invoke(main, ["score", str(world_ds), "--submission", str(sub), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    ol = s["open_loop"]
    assert ol["steer_mae_rad"] < 1e-9 and ol["speed_norm_mae"] < 1e-9
    assert ol["l2_stp3_3s_m"] < 0.05 and ol["l2_uniad_3s_m"] < 0.05
    assert s["episodes"] == 9 and s["explanations"]["with_explanation"] == 9 * 81
    per = pd.read_parquet(tmp_path / "o" / "per_episode.parquet")
    assert len(per) == 9 and {"episode_id", "l2_uniad_1s_m", "steer_mae_rad"} <= set(per.columns)


def test_score_equals_open_loop_evaluate(world_ds, tmp_path):
    s_eval = evaluate(world_ds, "pure-pursuit", tmp_path / "ev", EvalConfig(mode="open-loop", quiet=True))
    s_score = score_submission(world_ds, tmp_path / "ev" / "predictions.parquet", tmp_path / "sc")
    assert s_eval["open_loop"] == s_score["open_loop"]
    assert s_eval["open_loop"]["l2_uniad_3s_m"] > s_eval["open_loop"]["l2_uniad_1s_m"] > 0


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.drop(columns=["speed_norm"]), "missing column(s) speed_norm"),
    (lambda d: d.assign(extra=1), "unknown column(s) extra"),
    (lambda d: d.assign(steering=d["steering"].astype(str)), "must be a number"),
    (lambda d: d.drop(index=[5]), "missing frame(s), first missing frame 5"),
    (lambda d: pd.concat([d, d.iloc[[3]]]), "duplicate prediction"),
    (lambda d: d.assign(episode_id=d["episode_id"].where(d.index != 0, "ghost-episode")), "unknown episode"),
    (lambda d: d[d["episode_id"] != d["episode_id"].iloc[0]], "have no predictions"),
    (lambda d: d.assign(speed_norm=d["speed_norm"].where(d.index != 7, np.nan)), "NaN or infinite"),
    (lambda d: d.assign(steering=d["steering"].where(d.index != 9, np.inf)), "NaN or infinite"),
    (lambda d: d.assign(speed_norm=d["speed_norm"].where(d.index != 11, 1.2)), "outside [0, 1]"),
    (lambda d: d.assign(steering=d["steering"].where(d.index != 12, 2.0)), "beyond"),
    (lambda d: d.assign(frame_index=d["frame_index"].where(d.index != 80, 99)), "frame_index 99 outside"),
])
def test_invalid_submissions(world_ds, tmp_path, mutate, message):
    sub = tmp_path / "bad.parquet"
    _write_bound(mutate(expert_predictions(world_ds)), sub, mdnex.open_dataset(world_ds).fingerprint)
    with pytest.raises(MdnexError) as e:
        score_submission(world_ds, sub, tmp_path / "o")
    assert message in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert str(sub) in str(e.value)
    r = CliRunner().invoke(main, ["score", str(world_ds), "--submission", str(sub), "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and message in r.output and "Traceback" not in r.output


def _write_bound(df: pd.DataFrame, path, fingerprint: str) -> None:
    """Any DataFrame, bound to a dataset like write_submission does (so schema errors still show)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mdnex.eval.submission import FINGERPRINT_KEY

    table = pa.Table.from_pandas(df)
    pq.write_table(table.replace_schema_metadata({**(table.schema.metadata or {}),
                                                  FINGERPRINT_KEY: fingerprint.encode()}), path)


@pytest.mark.chaos
def test_a_submission_is_bound_to_its_dataset(world_ds, tmp_path):
    sub = tmp_path / "sub.parquet"
    expert_predictions(world_ds).to_parquet(sub)          # no fingerprint
    with pytest.raises(MdnexError, match="carries no dataset fingerprint"):
        score_submission(world_ds, sub, tmp_path / "o")
    write_submission(sub, expert_predictions(world_ds), "f" * 64)   # made on another dataset (other windows)
    r = CliRunner().invoke(main, ["score", str(world_ds), "--submission", str(sub), "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "was made on dataset ffffffffffff" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "o" / "summary.json").exists()


def test_not_parquet(world_ds, tmp_path):
    sub = tmp_path / "sub.parquet"
    sub.write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(MdnexError, match="not a readable Parquet"):
        score_submission(world_ds, sub, tmp_path / "o")
