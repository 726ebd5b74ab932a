"""The fault guard around plugin calls, on hand-made observations."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mdnex.eval.guard import ModelGuard, latency_budget_s, steer_valid_abs_rad
from mdnex.metrics.rules import load_rules
from mdnex.sim.observation import Actions, Observations


def _obs(ids=("a", "b", "c")) -> Observations:
    n = len(ids)
    return Observations(episode_ids=tuple(ids), frame_index=np.arange(n, dtype=np.int32), pose=np.zeros((n, 3)))


class Scripted:
    """act() behaves per episode id: 'raise', 'nan', 'fast', 'slow'."""

    def __init__(self, mode: dict, ret=None):
        self.mode, self.ret, self.calls = mode, ret, []

    def reset(self, infos):
        pass

    def act(self, obs):
        self.calls.append(obs.episode_ids)
        if self.ret is not None:
            return self.ret(obs)
        n = len(obs)
        steer, speed = np.zeros(n), np.full(n, 0.5)
        for i, e in enumerate(obs.episode_ids):
            m = self.mode.get(e)
            if m == "raise":
                raise ValueError(f"bad {e}")
            if m == "nan":
                steer[i] = np.nan
            if m == "slow":
                time.sleep(0.4)  # 0.13 s per episode of the batch of 3
        return Actions(steer, speed, explanation=tuple(f"x {e}" for e in obs.episode_ids))


def test_rules_values():
    r = load_rules()
    assert latency_budget_s(r) == 1.0 and steer_valid_abs_rad(r) == pytest.approx(np.pi / 2)


def test_exception_is_isolated_to_its_episode():
    plugin = Scripted({"b": "raise"})
    res = ModelGuard(plugin, budget_s=1.0).act(_obs())
    assert set(res.failures) == {1} and "ValueError: bad b" in res.failures[1]
    assert res.speed_norm.tolist() == [0.5, 0.0, 0.5] and res.explanation == ("x a", None, "x c")
    assert plugin.calls[0] == ("a", "b", "c") and ("a",) in plugin.calls and ("c",) in plugin.calls


def test_non_finite_fails_only_that_row():
    res = ModelGuard(Scripted({"c": "nan"}), budget_s=1.0).act(_obs())
    assert list(res.failures) == [2] and "non-finite" in res.failures[2]


def test_latency_overrun_fails_the_whole_call():
    g = ModelGuard(Scripted({"b": "slow"}), budget_s=0.1)
    assert not g.act(_obs()).failures  # the first query is exempt (warm-up)
    res = g.act(_obs())  # 0.4 s for 3 episodes: 0.13 s each, over 0.1 s
    assert sorted(res.failures) == [0, 1, 2] and all("latency" in r for r in res.failures.values())
    g0 = ModelGuard(Scripted({"b": "slow"}), budget_s=0.0)  # 0 = no budget
    assert not g0.act(_obs()).failures and not g0.act(_obs()).failures


@pytest.mark.parametrize("ret, needle", [
    (lambda o: (np.zeros(len(o)), np.zeros(len(o))), "not Actions"),
    # a wrong length is retried episode by episode (so innocent episodes of a batch stand): 0 for 1
    (lambda o: Actions(np.zeros(len(o) - 1), np.zeros(len(o) - 1)), "0 actions for 1 episodes"),
    (lambda o: Actions(np.zeros(len(o)), np.zeros(len(o)), explanation=("a", 3, "c")), "non-string explanation"),
    (lambda o: Actions(np.zeros(len(o)), np.zeros(len(o)), explanation=("a",)), "1 explanations"),
    (lambda o: Actions(np.zeros(len(o)), np.full(len(o), -0.2)), "outside [0, 1]"),
    (lambda o: Actions(np.full(len(o), 3.0), np.zeros(len(o))), "beyond"),
])
def test_malformed_answers(ret, needle):
    res = ModelGuard(Scripted({}, ret=ret), budget_s=1.0).act(_obs())
    assert len(res.failures) == 3 and all(needle in r for r in res.failures.values()), res.failures


def test_reset_failure_is_per_episode():
    class R:
        def reset(self, infos):
            if any(getattr(i, "episode_id", i) == "b" for i in infos):
                raise KeyError("b")

    g = ModelGuard(R(), budget_s=1.0)

    class Info:
        def __init__(self, e):
            self.episode_id = e

    fails = g.reset([Info("a"), Info("b"), Info("c")])
    assert list(fails) == [1] and fails[1].startswith("reset: plugin raised KeyError")


def test_subset_slices_every_per_episode_field():
    from dataclasses import fields

    from mdnex.eval.guard import subset
    from mdnex.sim.observation import AGENT_OBS_FIELDS, SENSOR_FIELDS, SIGNAL_OBS_FIELDS

    n = 3
    full = Observations(episode_ids=("a", "b", "c"), frame_index=np.arange(n, dtype=np.int32),
                        pose=np.arange(3 * n, dtype=float).reshape(n, 3), camera_jpeg=(b"a", None, b"c"),
                        camera_age_s=np.arange(n, dtype=float), camera_stale=np.array([True, False, True]),
                        goal=np.zeros((n, 5), np.float32), ego=np.zeros((n, 4), np.float32),
                        can=np.zeros((n, 4), np.float32), agents=np.zeros((n, 2, len(AGENT_OBS_FIELDS)), np.float32),
                        signals=np.zeros((n, 1, len(SIGNAL_OBS_FIELDS)), np.float32),
                        sensors=np.arange(n * len(SENSOR_FIELDS), dtype=float).reshape(n, -1))
    assert all(getattr(full, f.name) is not None for f in fields(full) if f.name != "bev")
    one = subset(full, [2])
    assert one.episode_ids == ("c",) and one.camera_jpeg == (b"c",)
    for f in fields(full):
        v = getattr(one, f.name)
        if isinstance(v, np.ndarray):
            assert len(v) == 1 and np.array_equal(v[0], getattr(full, f.name)[2]), f.name
