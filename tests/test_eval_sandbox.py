"""The plugin sandbox: a plugin that hangs, exits, crashes or is killed fails its episodes, not the run."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from chaos import tree_hashes
from click.testing import CliRunner
from test_eval_world import write_world

from mdnex.cli import main
from mdnex.eval import EvalConfig, evaluate
from mdnex.eval.loop import run_closed_loop
from mdnex.eval.sandbox import (
    MIN_QUERY_LIMIT_S,
    NO_BUDGET_LIMIT_S,
    STARTUP_ALLOWANCE_S,
    SandboxedModel,
    SandboxedPlugin,
)
from mdnex.metrics.rules import load_rules
from mdnex.plugin import ModelSpec
from mdnex.sim.observation import Observations

pytestmark = pytest.mark.chaos

CHAOS = textwrap.dedent('''
    import ctypes
    import os
    import signal
    import sys
    import time

    from mdnex.models.baselines.pure_pursuit import PurePursuitModel


    class Chaos(PurePursuitModel):
        """Pure pursuit that faults in act() on one episode (or on all: victim='*') from a frame on."""
        name = "chaos"
        description = "Pure pursuit with a process-level fault injected in act()."

        def __init__(self, fault="none", victim="*", at_frame=2):
            super().__init__()
            self.fault, self.victim, self.at_frame = fault, victim, at_frame

        def act(self, obs):
            if any(self.victim in ("*", e) and f >= self.at_frame for e, f in zip(obs.episode_ids, obs.frame_index)):
                if self.fault == "sleep":
                    time.sleep(3600)
                elif self.fault == "exit3":
                    sys.exit(3)
                elif self.fault == "os_exit0":
                    os._exit(0)
                elif self.fault == "segfault":
                    ctypes.string_at(0)
                elif self.fault == "interrupt":
                    raise KeyboardInterrupt
                elif self.fault == "oom":  # what the kernel's out-of-memory killer does
                    os.kill(os.getpid(), signal.SIGKILL)
            return super().act(obs)
''')

ECHO = textwrap.dedent('''
    import numpy as np
    from mdnex.sim.observation import Actions

    class Echo:
        """Answers zeros; needs no reset."""
        name = "echo"
        description = "Zeros for every episode."
        inputs = frozenset({"ego"})

        def reset(self, infos):
            pass

        def act(self, obs):
            return Actions(np.zeros(len(obs)), np.zeros(len(obs)), explanation=tuple(obs.episode_ids))
''')

FAULT_REASONS = {
    "exit3": r"plugin raised SystemExit: 3 at chaos_model\.py:\d+",
    "os_exit0": r"plugin process exited with code 0 during act\(\)",
    "segfault": r"plugin process died \(signal SIGSEGV\) during act\(\)",
    "interrupt": r"plugin raised KeyboardInterrupt at chaos_model\.py:\d+",
    "oom": r"plugin process died \(signal SIGKILL, e\.g\. out of memory\) during act\(\)",
}


@pytest.fixture(scope="module")
def small_world(tmp_path_factory) -> Path:
    """Four 4 s episodes (two logs): left-1-w00, left-1-w01, straight-0-w00, straight-0-w01."""
    return write_world(tmp_path_factory.mktemp("small-world") / "ds", kinds=("straight", "left"), window_s=4.0,
                       stride_s=8.0)


@pytest.fixture(scope="module", autouse=True)
def dataset_unchanged(small_world):
    """No chaos case may change a file of the dataset it evaluates."""
    before = tree_hashes(small_world)
    yield
    assert tree_hashes(small_world) == before, "a chaos case changed the dataset"


@pytest.fixture(scope="module")
def chaos(tmp_path_factory) -> str:
    f = tmp_path_factory.mktemp("plugins") / "chaos_model.py"
    f.write_text(CHAOS)
    return f"{f}:Chaos"


@pytest.fixture(scope="module")
def echo(tmp_path_factory) -> str:
    f = tmp_path_factory.mktemp("plugins") / "echo_model.py"
    f.write_text(ECHO)
    return f"{f}:Echo"


def _records(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in (out / "episodes").glob("*.json")}


def _obs(ids=("a", "b")) -> Observations:
    n = len(ids)
    return Observations(episode_ids=tuple(ids), frame_index=np.zeros(n, np.int32), pose=np.zeros((n, 3)),
                        ego=np.zeros((n, 4), np.float32))


def _gone(pid: int, within_s: float) -> bool:
    t_end = time.monotonic() + within_s
    while time.monotonic() < t_end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_hard_limits():
    sb = SandboxedPlugin(ModelSpec("expert"), budget_s=1.0)  # nothing starts before the first call
    assert sb._act_limit(3) == STARTUP_ALLOWANCE_S  # the first query: lazy initialisation
    sb._acted = True
    assert sb._act_limit(3) == 3.0  # budget x episodes of the call
    assert SandboxedPlugin(ModelSpec("expert"), 0.05)._reset_limit() == STARTUP_ALLOWANCE_S
    tight = SandboxedPlugin(ModelSpec("expert"), 0.05)
    tight._acted = True
    assert tight._act_limit(2) == MIN_QUERY_LIMIT_S
    none = SandboxedPlugin(ModelSpec("expert"), 0.0)  # budget 0 = none: a finite cap all the same
    none._acted = True
    assert none._act_limit(16) == NO_BUDGET_LIMIT_S
    qt = SandboxedPlugin(ModelSpec("expert"), 1.0, query_timeout_s=2.0)
    assert qt._act_limit(16) == qt._reset_limit() == 2.0 and qt._build_limit() == STARTUP_ALLOWANCE_S


def test_the_identity_child_is_handed_over_by_equality():
    """With --workers 1 the first item takes over the driver's child; model kwargs may be lists (unhashable)."""
    from mdnex.eval import runner

    spec = ModelSpec("pdm-planner", None, (("lateral_offsets_m", [0.0, 0.5]),))
    token = object()
    runner._hand_over(token, spec, 1.0, None)
    assert runner._take_over(ModelSpec("pdm-planner", None, (("lateral_offsets_m", [0.0, 0.5]),)), 1.0, None) is token
    assert runner._take_over(spec, 1.0, None) is None  # taken once


def test_a_plugin_sleeping_forever_times_out(small_world, chaos, tmp_path):
    out = tmp_path / "o"
    t0 = time.monotonic()
    s = evaluate(small_world, ModelSpec.of(chaos, kwargs={"fault": "sleep", "victim": "left-1-w00"}), out,
                 EvalConfig(batch_size=1, limit=2, quiet=True, query_timeout_s=0.5))
    assert time.monotonic() - t0 < 60
    rec = _records(out)
    assert rec["left-1-w00"]["status"] == "failed"
    assert rec["left-1-w00"]["reason"] == "plugin query timed out after 0.5 s (hard limit; --query-timeout)"
    assert rec["left-1-w00"]["summary"]["termination"] == "invalid_output"
    assert rec["left-1-w01"]["status"] == "ok" and rec["left-1-w01"]["summary"]["success"]
    assert (out / "summary.json").exists() and s["episodes_ok"] == 1 and s["sandbox"] is True
    assert s["latency"]["query_timeout_s"] == 0.5


def test_a_timeout_fails_its_whole_call(small_world, chaos):
    """Past the hard limit is a latency fault of the call, as the budget is: its batch mates fail too."""
    ds_eps = _episodes(small_world, ["left-1-w00", "left-1-w01"])
    rules = load_rules()
    with SandboxedModel(ModelSpec(chaos, None, (("fault", "sleep"), ("victim", "left-1-w00"))), 1.0,
                        query_timeout_s=0.5) as model:
        res = run_closed_loop(ds_eps, model, rules)
        child = model.plugin._proc
    assert [r.status for r in res] == ["failed", "failed"]
    assert {r.reason for r in res} == {"plugin query timed out after 0.5 s (hard limit; --query-timeout)"}
    assert child is None  # killed, and no fresh one was needed


def _episodes(root: Path, ids: list[str]):
    import mdnex

    ds = mdnex.open_dataset(root)
    return [ds.episode(e) for e in ids]


@pytest.mark.parametrize("fault", sorted(FAULT_REASONS))
def test_faults_inside_the_plugin_are_contained(small_world, chaos, fault):
    spec = ModelSpec(chaos, None, (("fault", fault), ("victim", "*")))
    with SandboxedModel(spec, 1.0) as model:
        (res,) = run_closed_loop(_episodes(small_world, ["straight-0-w00"]), model, load_rules())
    assert res.status == "failed" and re.fullmatch(FAULT_REASONS[fault], res.reason), res.reason
    assert res.outcome.termination == "invalid_output"
    assert len(res.steps) == 3 and res.steps["fault"].iloc[-1] == res.reason  # frames 0, 1 answered


def test_a_crash_in_one_episode_spares_its_batch_mates(small_world, chaos, tmp_path):
    """The child dies for one episode: the step is retried episode by episode in fresh children, which
    get the running episodes' reset infos again (pure pursuit keeps per-episode state from reset)."""
    out = tmp_path / "o"
    s = evaluate(small_world, ModelSpec.of(chaos, kwargs={"fault": "segfault", "victim": "left-1-w01"}), out,
                 EvalConfig(limit=3, quiet=True))
    rec = _records(out)
    assert rec["left-1-w01"]["status"] == "failed"
    assert rec["left-1-w01"]["reason"] == "plugin process died (signal SIGSEGV) during act()"
    for eid in ("left-1-w00", "straight-0-w00"):
        assert rec[eid]["status"] == "ok" and rec[eid]["summary"]["success"], rec[eid]
    assert s["episodes_ok"] == 2 and s["plugin_faults"]["episodes"] == 1 and not s["not_evaluated"]["episodes"]


def test_cli_exits_1_when_every_episode_fails(small_world, chaos, tmp_path):
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["evaluate", str(small_world), "--model", chaos, "--model-arg", "fault=os_exit0",
                                  "--model-arg", "at_frame=0", "--limit", "1", "--out", str(out), "-q"])
    assert r.exit_code == 1, r.output
    assert f"mdnex evaluate: no episode produced a result (1 failed, 0 not evaluated; see {out}/summary.json)" \
        in r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["episodes_ok"] == 0
    assert s["plugin_faults"]["reasons"] == {"left-1-w00": "plugin process exited with code 0 during act()"}


def test_workers_attribute_a_crash_to_the_plugin(small_world, chaos, tmp_path):
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["evaluate", str(small_world), "--model", chaos, "--model-arg", "fault=segfault",
                                  "--model-arg", "victim=left-1-w00", "--workers", "2", "--batch-size", "1",
                                  "--limit", "2", "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert "BrokenProcessPool" not in json.dumps(s) and not s["not_evaluated"]["episodes"]
    assert s["plugin_faults"]["reasons"] == {"left-1-w00": "plugin process died (signal SIGSEGV) during act()"}
    assert _records(out)["left-1-w01"]["status"] == "ok"


def test_no_sandbox_runs_the_plugin_in_process(small_world, chaos, tmp_path):
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["evaluate", str(small_world), "--model", chaos, "--model-arg", "fault=exit3",
                                  "--model-arg", "victim=left-1-w00", "--limit", "2", "--no-sandbox",
                                  "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["sandbox"] is False and s["episodes_ok"] == 1
    assert re.fullmatch(FAULT_REASONS["exit3"], s["plugin_faults"]["reasons"]["left-1-w00"])


def test_results_are_the_same_with_and_without_the_sandbox(small_world, tmp_path):
    a, b = tmp_path / "sandboxed", tmp_path / "in-process"
    sa = evaluate(small_world, "pure-pursuit", a, EvalConfig(quiet=True, batch_size=2))
    sb = evaluate(small_world, "pure-pursuit", b, EvalConfig(quiet=True, batch_size=2, sandbox=False))
    assert sa["sandbox"] and not sb["sandbox"] and sa["episodes_ok"] == 4
    assert (a / "run.json").read_text() == (b / "run.json").read_text()  # the same run identity
    for k in ("sr", "spl", "collision_rate", "sr_ci95", "model", "infractions"):
        assert sa[k] == sb[k], k
    ra, rb = _records(a), _records(b)
    assert ra.keys() == rb.keys()
    for eid in ra:
        assert ra[eid]["outcome"] == rb[eid]["outcome"] and ra[eid]["status"] == rb[eid]["status"]
        pa, pb = (pd.read_parquet(d / "episodes" / f"{eid}.parquet").drop(columns="latency_s") for d in (a, b))
        pd.testing.assert_frame_equal(pa, pb)
    # and a folder written with the sandbox resumes without it: nothing is recomputed
    again = evaluate(small_world, "pure-pursuit", a, EvalConfig(quiet=True, batch_size=2, sandbox=False))
    assert again["sr"] == sa["sr"] and again["latency"]["queries"] == sa["latency"]["queries"]


def test_the_child_ignores_ctrl_c_and_ends_with_close(echo):
    fds = len(os.listdir("/proc/self/fd"))
    model = SandboxedModel(ModelSpec(echo), 1.0)
    assert model.inputs == frozenset({"ego"}) and model.identity()["name"] == "echo"
    pid = model.plugin._proc.pid
    os.kill(pid, signal.SIGINT)  # the user's Ctrl-C reaches the whole process group
    out = model.plugin.act(_obs())
    assert out.explanation == ("a", "b") and not model.plugin.restarts
    model.close()
    assert _gone(pid, 0.1)  # reaped: no zombie left behind
    assert len(os.listdir("/proc/self/fd")) == fds  # no socket left open


def test_the_child_dies_with_its_parent(echo, tmp_path):
    script = textwrap.dedent(f'''
        import sys, time
        from mdnex.eval.sandbox import SandboxedModel
        from mdnex.plugin import ModelSpec
        m = SandboxedModel(ModelSpec({echo!r}), 1.0)
        m.inputs
        print(m.plugin._proc.pid, flush=True)
        time.sleep(60)
    ''')
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        parent.kill()
        parent.wait()
        assert _gone(child, 5.0)
    finally:
        parent.kill()
        parent.stdout.close()
