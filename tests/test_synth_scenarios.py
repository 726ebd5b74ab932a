"""Staged interactive scenarios of the synthetic world: assignment, staging, tags, episode column."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pandas as pd
import pytest

from mdnex import constants as C
from mdnex.converters.assemble import window_scenario
from mdnex.synth import scenarios
from mdnex.synth.scene import SceneSpec, generate, scenario_records, town_for

WHEELBASE = 2.588
T0_US = 1_533_100_000_000_000


def test_assignment_follows_the_documented_mix():
    mix = scenarios.assign(24, np.random.default_rng(0))
    count = Counter(mix)
    assert len(mix) == 24 and set(count) <= set(scenarios.SCENARIO_MIX)
    for kind, share in scenarios.SCENARIO_MIX.items():
        assert abs(count[kind] - share * 24) < 1.0, kind
    assert scenarios.assign(24, np.random.default_rng(0)) == mix


def _scene(kind: str, location: str = "singapore-onenorth", seed: int = 5):
    spec = SceneSpec(index=0, name="t", location=location, seed=seed, duration_s=20.0, t0_us=T0_US,
                     weather="sunny", time_of_day="day", scenario=kind)
    return generate(spec, town_for(location, 0), WHEELBASE)


@pytest.mark.parametrize("kind", ["lead_brake", "cut_in", "ped_crosswalk", "ped_midblock", "red_light",
                                  "unprotected_left", "stopped_vehicle", "stop_sign"])
def test_each_scenario_makes_the_expert_react(kind):
    g = _scene(kind)
    sim = g.sim
    assert sim.scenario == kind, f"{kind}: the staged interaction never reached the ego"
    inter = sim.interaction
    assert inter.shape == sim.ego.s.shape and inter.sum() >= 5
    reasons = {sim.ego.reason[k] for k in np.nonzero(inter)[0]}
    assert reasons <= set(scenarios.CAUSES[kind]), reasons
    # the interaction slows the expert: somewhere in it the ego is below 70 % of its top speed
    v = sim.ego.v
    assert v[inter].min() < 0.7 * v.max()
    # one tag record per stretch, all of this type, inside the scene
    recs = scenario_records(g, "scene-x", T0_US)
    assert recs and {r["type"] for r in recs} == {kind}
    assert all(T0_US <= r["start_us"] <= r["end_us"] <= T0_US + 20_000_000 for r in recs)


def test_nominal_scene_has_one_nominal_record():
    g = _scene(C.SCENARIO_NOMINAL)
    assert g.sim.scenario == C.SCENARIO_NOMINAL and not g.sim.interaction.any()
    (rec,) = scenario_records(g, "scene-x", T0_US)
    assert rec["type"] == C.SCENARIO_NOMINAL


def test_unprotected_left_yields_on_a_shared_green():
    g = _scene("unprotected_left")
    town, sim = g.sim.town, g.sim
    k = np.nonzero(sim.interaction)[0]
    jid = sim.ego.reason_ref[k[0]]
    j = town.junctions[jid]
    assert j.signal.permissive
    # while it yields, its own approach shows green (it waits for oncoming traffic, not for the light)
    app = next(a for s_stop, jj, a in sim.ego.path.stops if jj == jid)
    assert (sim.signal_state[k, jid, app] == 2).any()


class _Log:
    def __init__(self, tags, labelled=True):
        self.scenario_tags, self.scenario_labelled = tags, labelled


def test_window_scenario_overlap_rule():
    s = 1_000_000
    tags = pd.DataFrame([{"start_us": 10 * s, "end_us": 14 * s, "type": "cut_in"}])
    ts = lambda a, b: np.arange(a * s, b * s + 1, s // 10)  # noqa: E731
    # judged part = the window minus its last 2 s; 1 s of overlap is enough
    assert window_scenario(_Log(tags), ts(4, 12)) == C.SCENARIO_NOMINAL  # judged 4..10: touches only
    assert window_scenario(_Log(tags), ts(0, 8)) == C.SCENARIO_NOMINAL
    assert window_scenario(_Log(tags), ts(5, 13)) == "cut_in"            # judged 5..11: 1 s
    assert window_scenario(_Log(tags), ts(8, 16)) == "cut_in"            # judged 8..14: 4 s
    assert window_scenario(_Log(None), ts(0, 8)) == C.SCENARIO_NOMINAL
    assert window_scenario(_Log(None, labelled=False), ts(0, 8)) == C.SCENARIO_UNLABELLED


def test_scenario_tags_reach_the_episodes_and_subset(tmp_path):
    from click.testing import CliRunner

    from mdnex import open_dataset
    from mdnex.cli import main
    from mdnex.synth.run import SynthConfig, synthesize

    raw = tmp_path / "raw"
    synthesize(raw, SynthConfig(scenes=2, seed=3, formats=("nuscenes",), render=False, segment_s=12.0))
    tags = [json.loads(line) for line in (raw / "nuscenes" / "scenario_tags.jsonl").read_text().splitlines()]
    assert {t["source_id"] for t in tags} == {"scene-0001", "scene-0002"}
    r = CliRunner().invoke(main, ["convert", "nuscenes", "--dataroot", str(raw / "nuscenes"), "--version",
                                  "v1.0-synth", "--out", str(tmp_path / "ds"), "--window-s", "8", "--stride-s",
                                  "2", "-q"])
    assert r.exit_code == 0, r.output
    eps = open_dataset(tmp_path / "ds").episodes
    assert set(eps["scenario"]) <= set(C.SCENARIO_VALUES) and C.SCENARIO_UNLABELLED not in set(eps["scenario"])
    kinds = {t["type"] for t in tags} - {C.SCENARIO_NOMINAL}
    assert kinds and kinds & set(eps["scenario"])
    kind = sorted(kinds & set(eps["scenario"]))[0]
    r = CliRunner().invoke(main, ["subset", "--from", str(tmp_path / "ds"), "--to", str(tmp_path / "sub"),
                                  "--where", f"scenario == '{kind}'"])
    assert r.exit_code == 0, r.output
    sub = open_dataset(tmp_path / "sub").episodes
    assert len(sub) and set(sub["scenario"]) == {kind}
