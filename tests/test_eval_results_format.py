"""The typed results format: RunSummary and EpisodeResult round trips, schema versions, record registry."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from mdnex.errors import MdnexError
from mdnex.eval import codec
from mdnex.eval.results import SCHEMA_VERSION, EpisodeResult, episode_paths, load_episode, read_result, write_result
from mdnex.eval.summary import RunSummary, read_summary, write_summary
from mdnex.metrics.outcome import EpisodeOutcome, Infraction

RUN = {"model": "m", "rules_hash": "r" * 64}


def _outcome(eid: str = "e0", ok: bool = False) -> EpisodeOutcome:
    infr = () if ok else (Infraction("OFF_ROAD", 31, 3.1, "major"),
                          Infraction("CONTACT", 12, 1.2, "minor", agent_id="car7", agent_class="vehicle"))
    return EpisodeOutcome(
        episode_id=eid, log_id="log-0", source="waymo", tags=("day",), success=ok, spl=0.9 if ok else 0.0,
        goal_reached=ok, termination="goal" if ok else "off_road", termination_step=31, termination_time_s=3.1,
        path_length_m=30.0, optimal_length_m=29.0, progress_ratio=0.5, infractions=infr, stale_share=0.0,
        queries=3, log_inconsistent=0, trajectory=np.arange(8.0).reshape(2, 4))


def _steps() -> pd.DataFrame:
    return pd.DataFrame({"step": np.arange(3), "frame_index": np.arange(3), "x_m": np.arange(3.0),
                         "y_m": np.zeros(3), "yaw_rad": np.zeros(3), "explanation": ["go", None, "stop"]})


def _summary(**kw) -> RunSummary:
    fields = {"rules_version": "2.0.0", "rules_hash": "r" * 64, "dataset_fingerprint": "d" * 64,
              "model": {"name": "m", "config_hash": "c", "privileged": False}, "episodes": 2,
              "metrics": {"sr": 0.5, "sr_ci95": [0.0, 1.0], "infractions": {"OFF_ROAD": 0.5}},
              "track": "sensor", "agents": "log", "split": "test"}
    return RunSummary(**{**fields, **kw})


def test_run_summary_round_trip(tmp_path):
    s = _summary()
    d = s.to_dict()
    assert d["schema_version"] == SCHEMA_VERSION and d["sr"] == 0.5 and "metrics" not in d  # metrics at top level
    assert RunSummary.from_dict(d, "x") == s
    write_summary(tmp_path, s)
    assert read_summary(tmp_path) == s


def test_summary_without_version_is_version_1(tmp_path):
    d = _summary().to_dict()
    del d["schema_version"]
    s = RunSummary.from_dict(d, "x")
    assert s.schema_version == 1 and s.metrics["sr"] == 0.5 and s.track == "sensor"


def test_unknown_schema_version_is_one_line_error_naming_the_file(tmp_path):
    (tmp_path / "summary.json").write_text(json.dumps({**_summary().to_dict(), "schema_version": 99}))
    with pytest.raises(MdnexError, match="schema_version 99 is not supported") as e:
        read_summary(tmp_path)
    assert str(tmp_path / "summary.json") in str(e.value) and "\n" not in str(e.value)
    write_result(tmp_path, EpisodeResult("e0", "closed-loop", _outcome(), _steps()), RUN)
    _, js = episode_paths(tmp_path, "e0")
    js.write_text(json.dumps({**json.loads(js.read_text()), "schema_version": 3}))
    with pytest.raises(MdnexError, match="schema_version 3 is not supported") as e:
        load_episode(tmp_path, "e0")
    assert str(js) in str(e.value)
    assert read_result(tmp_path, "e0", RUN) is None  # a resumed run evaluates it again


def test_summary_validation():
    with pytest.raises(MdnexError, match=r"missing keys \['rules_hash'\]"):
        RunSummary.from_dict({"rules_version": "1", "dataset_fingerprint": "d", "model": "m"}, "x")
    with pytest.raises(ValueError, match="track must be one of"):
        _summary(track="air")
    with pytest.raises(ValueError, match="summary field names"):
        _summary(metrics={"track": 1})


def test_episode_result_round_trip(tmp_path):
    res = EpisodeResult("e0", "closed-loop", _outcome(), _steps(), record={"note": (1, 2)})
    write_result(tmp_path, res, RUN)
    back = load_episode(tmp_path, "e0")
    assert back.run == RUN and back.status == "ok" and back.record == {"note": (1, 2)}
    assert isinstance(back.outcome, EpisodeOutcome) and back.schema_version == SCHEMA_VERSION
    assert [i.to_dict() for i in back.outcome.infractions] == [i.to_dict() for i in res.outcome.infractions]
    assert np.array_equal(back.outcome.trajectory, res.outcome.trajectory)
    assert back.steps["explanation"].iloc[2] == "stop"
    d = back.to_dict()
    assert d["schema_version"] == SCHEMA_VERSION and d["outcome"]["__dataclass__"] == "EpisodeOutcome"
    assert EpisodeResult.from_dict(d, "x").outcome.spl == 0.0


def test_version_1_episode_files_still_decode(tmp_path):
    """Files of the previous writer: ``result_version`` and module paths, no ``schema_version``."""
    write_result(tmp_path, EpisodeResult("e0", "closed-loop", _outcome(), _steps()), RUN)
    _, js = episode_paths(tmp_path, "e0")
    d = json.loads(js.read_text())
    del d["schema_version"]
    d["result_version"] = 1
    d["outcome"]["__dataclass__"] = "mdnex.metrics.outcome:EpisodeOutcome"
    for i in d["outcome"]["fields"]["infractions"]["__tuple__"]:
        i["__dataclass__"] = "mdnex.metrics.outcome:Infraction"
    js.write_text(json.dumps(d))
    back = read_result(tmp_path, "e0", RUN)
    assert back is not None and back.schema_version == 1 and back.outcome.infractions[0].name == "OFF_ROAD"


def test_codec_writes_registry_names_only():
    assert codec.encode(Infraction("CONTACT", 1, 0.1, "minor"))["__dataclass__"] == "Infraction"
    with pytest.raises(TypeError, match="not a registered result record type"):
        codec.encode(RunSummary("1", "h", "d", "m"))
    with pytest.raises(MdnexError, match="not a registered record type"):
        codec.decode({"__dataclass__": "mdnex.eval.summary:RunSummary", "fields": {}})
