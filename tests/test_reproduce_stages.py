"""The resumable stage runner behind ``mdnex reproduce``: markers, reuse, timings, peak memory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mdnex.errors import MdnexError
from mdnex.leaderboard.reproduce import discover
from mdnex.leaderboard.stages import Stage, run_pipeline


def write_token(path: str, text: str, alloc_mb: int = 0) -> None:
    """Stage function used by the tests (runs in the child process)."""
    if alloc_mb:
        a = np.ones(alloc_mb * 2**20 // 8)
        a.sum()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "a") as f:
        f.write(text + "\n")


def timed(path: str, sleep_s: float, partner: str | None = None, wait_s: float = 60.0) -> None:
    """Record when this stage ran (start, end) and, with ``partner``, whether the partner stage was
    running at the same time: each announces itself with ``<path>.started`` and waits (up to
    ``wait_s``) for the other's, so the check does not depend on how fast processes start."""
    import time

    t0 = time.time()
    Path(path + ".started").parent.mkdir(parents=True, exist_ok=True)
    Path(path + ".started").write_text("")
    met = None
    if partner is not None:
        while not Path(partner + ".started").exists() and time.time() - t0 < wait_s:
            time.sleep(0.05)
        met = Path(partner + ".started").exists()
    time.sleep(sleep_s)
    Path(path).write_text(json.dumps([t0, time.time(), met]))


def fail_stage(path: str) -> None:
    raise MdnexError(path, "input is truncated")


FN = "test_reproduce_stages:write_token"


def _stages(out: Path, alloc=(0, 0)):
    return [Stage("a", func=FN, kwargs={"path": str(out / "a.txt"), "text": "a", "alloc_mb": alloc[0]},
                  outputs=("a.txt",)),
            Stage("b", func=FN, kwargs={"path": str(out / "b.txt"), "text": "b", "alloc_mb": alloc[1]},
                  outputs=("b.txt",), after=("a",))]


@pytest.fixture
def env(monkeypatch):
    import os

    tests = str(Path(__file__).parent)
    monkeypatch.setenv("PYTHONPATH", tests + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return None


def test_stages_run_once_and_are_reused(tmp_path, env):
    out = tmp_path / "out"
    lines = []
    recs = run_pipeline(_stages(out, alloc=(0, 300)), out, quiet=True, echo=lines.append)
    assert [r.status for r in recs] == ["done", "done"]
    st = json.loads((out / "stages.json").read_text())
    assert [s["name"] for s in st["stages"]] == ["a", "b"]
    # peak memory is per stage: b allocated 300 MB more than a
    assert st["stages"][1]["peak_rss_mb"] > st["stages"][0]["peak_rss_mb"] + 250
    assert all(s["wall_s"] > 0 for s in st["stages"])
    recs = run_pipeline(_stages(out, alloc=(0, 300)), out, quiet=True, echo=lines.append)
    assert [r.status for r in recs] == ["reused", "reused"]
    assert (out / "a.txt").read_text() == "a\n" and (out / "b.txt").read_text() == "b\n"
    assert any("reused" in ln for ln in lines) and any("[2/2] b: done" in ln for ln in lines)


def test_changed_or_missing_upstream_reruns_downstream(tmp_path, env):
    out = tmp_path / "out"
    run_pipeline(_stages(out), out, quiet=True, echo=lambda s: None)
    (out / "a.txt").unlink()  # output gone -> a reruns -> b (depends on a) reruns too
    recs = run_pipeline(_stages(out), out, quiet=True, echo=lambda s: None)
    assert [r.status for r in recs] == ["done", "done"]
    assert (out / "b.txt").read_text() == "b\nb\n"
    st = _stages(out)
    st[1] = Stage("b", func=FN, kwargs={"path": str(out / "b.txt"), "text": "B"}, outputs=("b.txt",), after=("a",))
    recs = run_pipeline(st, out, quiet=True, echo=lambda s: None)
    assert [r.status for r in recs] == ["reused", "done"]


def test_failed_stage_is_one_line_and_not_marked(tmp_path, env):
    out = tmp_path / "out"
    st = [_stages(out)[0], Stage("bad", func="test_reproduce_stages:fail_stage",
                                 kwargs={"path": "scene-0001.json"}, after=("a",))]
    with pytest.raises(MdnexError) as e:
        run_pipeline(st, out, quiet=True, echo=lambda s: None)
    msg = str(e.value)
    assert "\n" not in msg and "stage bad" in msg and "scene-0001.json: input is truncated" in msg
    assert not (out / ".stages" / "bad.json").exists() and (out / ".stages" / "a.json").exists()
    st_json = json.loads((out / "stages.json").read_text())
    assert st_json["stages"][-1]["status"] == "failed"


def test_discover_real_inputs(realdata, tmp_path):
    found = discover((realdata,))
    assert any(p.name == "womd_scenario_input.tfrecord" for p in found["waymo"])
    with pytest.raises(MdnexError, match="no nuScenes dataroot"):
        discover((tmp_path,))


def test_independent_stages_run_together_dependent_ones_wait(tmp_path, env):
    out = tmp_path / "out"
    fn = "test_reproduce_stages:timed"
    a_path, b_path = str(out / "a.json"), str(out / "b.json")
    # a and b wait for each other: run one after the other, a would give up after 20 s and say so
    st = [Stage("a", func=fn, kwargs={"path": a_path, "sleep_s": 0.1, "partner": b_path, "wait_s": 20.0}),
          Stage("b", func=fn, kwargs={"path": b_path, "sleep_s": 0.1, "partner": a_path, "wait_s": 20.0}),
          Stage("c", func=fn, kwargs={"path": str(out / "c.json"), "sleep_s": 0.1}, after=("a",))]
    recs = run_pipeline(st, out, quiet=True, echo=lambda s: None, jobs=2)
    assert [r.name for r in recs] == ["a", "b", "c"] and all(r.status == "done" for r in recs)
    a, b, c = (json.loads((out / f"{n}.json").read_text()) for n in "abc")
    assert a[2] is True and b[2] is True         # a and b ran at the same time
    assert c[0] >= a[1]                          # c started after its dependency ended
    with pytest.raises(ValueError, match="do not come before it"):
        run_pipeline([Stage("x", func=fn, kwargs={}, after=("y",))], out, quiet=True, echo=lambda s: None)


def test_plan_evaluates_every_bundled_model_in_both_agent_modes(tmp_path):
    from mdnex.leaderboard.reproduce import DEFAULT_MODELS, ReproduceConfig, eval_dir, evaluate_stage, plan, result_dirs
    from mdnex.plugin import BUILTIN_MODELS

    assert DEFAULT_MODELS == tuple(BUILTIN_MODELS) and "pdm-planner" in DEFAULT_MODELS
    st = plan(ReproduceConfig(out=tmp_path))
    evals = [f"evaluate-{m}" for m in DEFAULT_MODELS] + [f"evaluate-{m}-reactive" for m in DEFAULT_MODELS]
    assert [s.name for s in st] == ["synth", "synth-bddx", "convert-nuscenes", "convert-waymo", "convert-bddx",
                                    "subset", "subset-full", *evals, "explain-bddx-xyz-drive", "report"]
    by = {s.name: s for s in st}
    # the paper's subset leaves BDD-X out and does not wait for it; the full preset takes every source
    assert by["subset"].after == ("convert-nuscenes", "convert-waymo")
    assert not any("bddx" in i for i in by["subset"].kwargs["inputs"])
    assert by["subset-full"].kwargs["preset"] == "md-nex-outdoor" and len(by["subset-full"].kwargs["inputs"]) == 3
    explain = by["explain-bddx-xyz-drive"].kwargs
    assert explain["config"]["mode"] == "open-loop" and explain["config"]["split"] == "test"
    assert explain["dataset"] == str(tmp_path.resolve() / "datasets" / "bddx")
    assert by["report"].kwargs["explained"] == [f"{eval_dir('v2')}/open-loop/bddx/xyz-drive"]
    no_bddx = plan(ReproduceConfig(out=tmp_path, bddx_clips=0))
    assert not any("bddx" in s.name or s.name == "subset-full" for s in no_bddx)
    for m in DEFAULT_MODELS:
        for agents in ("log", "reactive"):
            kw = by[evaluate_stage(m, agents)].kwargs
            assert kw["model"] == m and kw["config"]["agents"] == agents and kw["config"]["split"] == "test"
            assert kw["out"] == str(tmp_path.resolve() / eval_dir("v2", agents) / m)
    # every stage is a library call: the leaderboard layer drives no command line
    assert all(s.func.startswith("mdnex.leaderboard.reproduce:") for s in st)
    json.dumps([s.kwargs for s in st])
    assert by["report"].after == (*evals, "explain-bddx-xyz-drive")
    assert by["report"].kwargs["agents"] == ["log", "reactive"]
    only = plan(ReproduceConfig(out=tmp_path, models=("random",), agents=("reactive",)))
    assert not any(s.name.startswith("explain-") for s in only)     # random writes no explanations
    assert [s.name for s in only][-2:] == ["evaluate-random-reactive", "report"]
    with pytest.raises(ValueError, match="unknown agent mode"):
        ReproduceConfig(out=tmp_path, agents=("replay",))
    # results of the layout before agent modes (eval/v2-<hash>/<model>) still count as logged agents
    base = tmp_path / eval_dir("v2")
    for d in (base / "expert", base / "reactive" / "expert", base / "log" / "random"):
        d.mkdir(parents=True)
        (d / "summary.json").write_text("{}")
    found = result_dirs(base, ["expert", "random"], ["log", "reactive"])
    assert found == {"log": [base / "expert", base / "log" / "random"], "reactive": [base / "reactive" / "expert"]}


def test_discover_finds_bddx_clips_only_with_their_videos(tmp_path):
    from mdnex.leaderboard.reproduce import discover

    nus = tmp_path / "nus" / "v1.0-mini"
    nus.mkdir(parents=True)
    for t in ("scene.json", "sample.json"):
        (nus / t).write_text("[]")
    clips = tmp_path / "bddx"
    (clips / "videos").mkdir(parents=True)
    (clips / "info").mkdir()
    (clips / "BDD-X-Annotations_v1.csv").write_text("Input.Video\n")
    (clips / "train.txt").write_text("")
    csv_only = tmp_path / "published"           # the published CSV alone: annotation-only, nothing to score
    csv_only.mkdir()
    (csv_only / "BDD-X-Annotations_v1.csv").write_text("Input.Video\n")
    found = discover((tmp_path,))
    assert [b.annotations for b in found["bddx"]] == [str(clips / "BDD-X-Annotations_v1.csv")]
    b = found["bddx"][0]
    assert (b.videos, b.info, b.splits) == (str(clips / "videos"), str(clips / "info"), str(clips))


def sleep_forever(path: str) -> None:
    """Stage function: announce this process's pid, then never finish."""
    import os
    import time

    Path(path).write_text(str(os.getpid()))
    while True:
        time.sleep(0.1)


@pytest.mark.chaos
def test_killing_the_runner_ends_its_running_stages(tmp_path, env):
    import os
    import signal
    import subprocess
    import sys
    import time

    pid_file = tmp_path / "stage.pid"
    runner = ("import sys; from pathlib import Path; from mdnex.leaderboard.stages import Stage, run_pipeline; "
              f"run_pipeline([Stage('s', func='test_reproduce_stages:sleep_forever', "
              f"kwargs={{'path': {str(pid_file)!r}}})], Path({str(tmp_path)!r}), quiet=True, echo=lambda s: None)")
    p = subprocess.Popen([sys.executable, "-c", runner], env=os.environ.copy())
    deadline = time.time() + 60
    while not pid_file.exists() and time.time() < deadline:
        time.sleep(0.05)
    assert pid_file.exists(), "the stage never started"
    stage_pid = int(pid_file.read_text())
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    deadline = time.time() + 10
    while time.time() < deadline:
        try:
            os.kill(stage_pid, 0)
        except ProcessLookupError:
            break
        # reap it if it became our zombie (it is the runner's child, re-parented to init otherwise)
        time.sleep(0.05)
    else:
        os.kill(stage_pid, signal.SIGKILL)
        raise AssertionError("the stage outlived its killed runner by 10 s")
