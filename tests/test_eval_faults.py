"""A deliberately broken plugin is contained: its faulty episodes fail as INVALID_OUTPUT, the rest score."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_eval_world import world_ds  # noqa: F401  (fixture)

from mdnex.cli import main
from mdnex.errors import MdnexError
from mdnex.eval import EvalConfig, evaluate
from mdnex.plugin import ModelSpec

pytestmark = pytest.mark.chaos

BROKEN = textwrap.dedent('''
    import time
    import numpy as np
    from mdnex.models.baselines.pure_pursuit import PurePursuitModel
    from mdnex.sim.observation import Actions

    class Broken(PurePursuitModel):
        """Pure pursuit that misbehaves on chosen episodes at chosen frames."""
        name = "broken"
        description = "Pure pursuit with faults injected per episode."

        def __init__(self, slow=False):
            super().__init__()
            self.slow = slow

        def act(self, obs):
            a = super().act(obs)
            steer, speed = a.steer_rad.copy(), a.speed_norm.copy()
            for i, (eid, fi) in enumerate(zip(obs.episode_ids, obs.frame_index)):
                if eid == "straight-0-w00" and fi >= 3:
                    raise RuntimeError("deliberate crash")
                if eid == "left-1-w00" and fi == 4:
                    steer[i] = np.nan
                if eid == "right-2-w00" and fi == 2:
                    speed[i] = 1.5
                if self.slow and eid == "straight-0-w01" and fi == 6:
                    time.sleep(0.3)  # over the 0.05 s budget of tight_rules
            return Actions(steer, speed)
''')

FAULTY = {"straight-0-w00": "RuntimeError: deliberate crash", "left-1-w00": "non-finite",
          "right-2-w00": "outside [0, 1]"}


@pytest.fixture()
def broken_plugin(tmp_path) -> str:
    f = tmp_path / "broken_model.py"
    f.write_text(BROKEN)
    return f"{f}:Broken"


@pytest.fixture()
def tight_rules(tmp_path) -> str:
    from mdnex.metrics.rules import RULES_DIR

    text = (RULES_DIR / "v1.yaml").read_text()
    assert "latency_budget_s: 1.0" in text
    p = tmp_path / "v1-tight.yaml"
    p.write_text(text.replace("latency_budget_s: 1.0", "latency_budget_s: 0.05"))
    return str(p)


def _episode_json(out: Path, eid: str) -> dict:
    return json.loads((out / "episodes" / f"{eid}.json").read_text())


def test_broken_plugin_is_contained(world_ds, broken_plugin, tmp_path):
    out = tmp_path / "out"
    s = evaluate(world_ds, broken_plugin, out, EvalConfig(quiet=True))  # all 9 episodes in one batch
    assert s["episodes"] == 9
    assert s["plugin_faults"]["episodes"] == len(FAULTY)
    for eid, needle in FAULTY.items():
        rec = _episode_json(out, eid)
        assert rec["status"] == "failed" and needle in rec["reason"], rec["reason"]
        assert rec["summary"]["termination"] == "invalid_output"
        assert any(i["name"] == "INVALID_OUTPUT" for i in rec["summary"]["infractions"])
        assert needle in s["plugin_faults"]["reasons"][eid]
    others = sorted(set(s_ep.stem for s_ep in (out / "episodes").glob("*.json")) - set(FAULTY))
    assert len(others) == 6
    for eid in others:  # the batch mates of the faulty episodes drove on and scored
        rec = _episode_json(out, eid)
        assert rec["status"] == "ok" and rec["summary"]["success"], rec["summary"]
    assert s["infractions"]["INVALID_OUTPUT"] == pytest.approx(3 / 9)
    assert s["sr"] == pytest.approx(6 / 9)


def test_latency_over_budget_fails_the_episode(world_ds, broken_plugin, tight_rules, tmp_path):
    out = tmp_path / "out"
    slow = ModelSpec.of(broken_plugin, kwargs={"slow": True})
    s = evaluate(world_ds, slow, out, EvalConfig(rules=tight_rules, batch_size=1, quiet=True))
    rec = _episode_json(out, "straight-0-w01")
    assert rec["status"] == "failed" and "latency" in rec["reason"] and "budget of 0.05 s" in rec["reason"]
    assert rec["summary"]["termination"] == "invalid_output"
    assert s["latency"]["budget_s"] == 0.05 and s["latency"]["budget_from_rules"]
    assert _episode_json(out, "straight-0-w02")["summary"]["success"]
    # the same run without a budget: nothing fails for time
    s2 = evaluate(world_ds, slow, tmp_path / "nobudget",
                  EvalConfig(rules=tight_rules, batch_size=1, quiet=True, latency_budget_s=0.0, limit=5))
    assert "straight-0-w01" not in s2["plugin_faults"]["reasons"] and not s2["latency"]["budget_from_rules"]


def test_resume_skips_finished_episodes(world_ds, tmp_path):
    out = tmp_path / "out"
    first = evaluate(world_ds, "pure-pursuit", out, EvalConfig(limit=4, quiet=True, batch_size=2))
    assert first["episodes"] == 4
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    assert len(stamps) == 4
    full = evaluate(world_ds, "pure-pursuit", out, EvalConfig(quiet=True, batch_size=2))
    assert full["episodes"] == 9
    for name, t in stamps.items():  # untouched: read back, not recomputed
        assert (out / "episodes" / name).stat().st_mtime_ns == t
    again = evaluate(world_ds, "pure-pursuit", tmp_path / "fresh", EvalConfig(quiet=True, batch_size=2))
    for k in ("sr", "spl", "collision_rate", "sr_ci95"):
        assert full[k] == again[k]


def test_results_of_another_run_are_refused(world_ds, tmp_path):
    out = tmp_path / "out"
    evaluate(world_ds, "constant-velocity", out, EvalConfig(limit=1, quiet=True))
    with pytest.raises(MdnexError, match="different run"):
        evaluate(world_ds, "pure-pursuit", out, EvalConfig(limit=1, quiet=True))


def test_cli_errors_are_one_line(world_ds, tmp_path):
    r = CliRunner().invoke(main, ["evaluate", str(world_ds), "--model", "nope", "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and r.output.strip().count("\n") == 0 and "unknown model" in r.output
    r = CliRunner().invoke(main, ["evaluate", str(tmp_path / "missing"), "--model", "expert",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "no such dataset" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["evaluate", str(world_ds), "--model", "expert", "--split", "train",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "no episodes in split 'train'" in r.output


BAD_CONFIGS = [({"mode": "closed"}, "--mode"), ({"agents": "idm"}, "--agents"), ({"batch_size": 0}, "--batch-size"),
               ({"limit": 0}, "--limit"), ({"executor": "dask"}, "--executor"),
               ({"latency_budget_s": -1.0}, "--latency-budget"), ({"query_timeout_s": 0.0}, "--query-timeout")]


@pytest.mark.parametrize("bad, option", BAD_CONFIGS)
def test_bad_eval_config_names_the_option(bad, option):
    with pytest.raises(MdnexError, match=f"^{option}: "):
        EvalConfig(**bad)
    assert ModelSpec.of("random", kwargs={"seed": 7, "a": 1}) == ModelSpec("random", None, (("a", 1), ("seed", 7)))


def test_damaged_results_are_recomputed(world_ds, tmp_path):
    out = tmp_path / "out"
    first = evaluate(world_ds, "pure-pursuit", out, EvalConfig(limit=3, quiet=True))
    js = sorted((out / "episodes").glob("*.json"))
    js[0].write_text("{not json")
    rec = json.loads(js[1].read_text())
    rec["outcome"] = {"__dataclass__": "os:system", "fields": {}}  # must never be imported
    js[1].write_text(json.dumps(rec))
    again = evaluate(world_ds, "pure-pursuit", out, EvalConfig(limit=3, quiet=True))
    assert again["sr"] == first["sr"] and again["episodes"] == 3
    for p in js[:2]:
        assert json.loads(p.read_text())["outcome"]["__dataclass__"] == "EpisodeOutcome"


def test_codec_refuses_foreign_classes():
    from mdnex.eval.codec import decode

    with pytest.raises(MdnexError, match="not a registered record type"):
        decode({"__dataclass__": "subprocess:Popen", "fields": {"args": ["true"]}})


def test_broken_episode_file_is_reported_and_the_rest_scores(world_ds, tmp_path):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(world_ds, ds)
    victim = ds / "episodes" / "left-1-w01" / "agents.parquet"
    victim.write_bytes(victim.read_bytes()[:40])  # truncated
    r = CliRunner().invoke(main, ["evaluate", str(ds), "--model", "pure-pursuit", "--batch-size", "3",
                                  "--out", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 1
    err = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and ("left-1-w01" in err[0] or "agents.parquet" in err[0]), r.output
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["episodes"] == 8 and list(s["not_evaluated"]["errors"]) == ["left-1-w01"]
    assert not (tmp_path / "o" / "episodes" / "left-1-w01.json").exists()


EXITING = textwrap.dedent('''
    import sys
    import numpy as np
    from mdnex.models.baselines.pure_pursuit import PurePursuitModel
    from mdnex.sim.observation import Actions

    class Exiting(PurePursuitModel):
        """Pure pursuit that calls sys.exit on one episode and answers with the wrong length on another."""
        name = "exiting"
        description = "Pure pursuit that exits or miscounts on chosen episodes."

        def act(self, obs):
            a = super().act(obs)
            if "straight-0-w00" in obs.episode_ids and obs.frame_index[0] >= 3:
                sys.exit(3)
            if "left-1-w00" in obs.episode_ids and obs.frame_index[0] == 4:
                return Actions(np.append(a.steer_rad, 0.0), np.append(a.speed_norm, 0.0))
            return a
''')


def test_sys_exit_and_a_wrong_length_fail_only_their_episodes(world_ds, tmp_path):  # noqa: F811
    f = tmp_path / "exiting_model.py"
    f.write_text(EXITING)
    s = evaluate(world_ds, f"{f}:Exiting", tmp_path / "o", EvalConfig(split="all", quiet=True))
    per = {json.loads(p.read_text())["episode_id"]: json.loads(p.read_text())
           for p in (tmp_path / "o" / "episodes").glob("*.json")}
    bad = {e for e, r in per.items() if r.get("status") == "failed" or r.get("reason")}
    assert bad == {"straight-0-w00", "left-1-w00"}, bad
    reasons = {e: per[e].get("reason") or "" for e in bad}
    assert "SystemExit" in reasons["straight-0-w00"]
    assert "2 actions for 1 episodes" in reasons["left-1-w00"]
    assert s["episodes"] == len(per) and s["sr"] > 0
