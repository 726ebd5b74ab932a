"""Expert consistency on real episodes: WOMD scenario and ScenarioNet nuScenes / Waymo logs."""

from __future__ import annotations

import numpy as np
import pytest

from mdnex.io.reader import Dataset
from mdnex.metrics.aggregate import summarize
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.sim import bicycle


@pytest.fixture(scope="module")
def real_episodes(realdata, tmp_path_factory):
    from mdnex.converters.scenarionet.importer import convert_scenarionet
    from mdnex.converters.waymo.convert import convert_waymo

    out = tmp_path_factory.mktemp("real")
    convert_waymo([str(realdata / "waymo" / "womd_scenario_input.tfrecord")], out / "womd")
    convert_scenarionet(str(realdata / "scenarionet"), out / "sn")
    return list(Dataset(out / "womd")) + list(Dataset(out / "sn"))


def test_expert_scores_full_marks_on_real_logs(real_episodes):
    rules = load_rules()
    assert len(real_episodes) == 4
    sim = BatchRollout(real_episodes, rules, frozenset({"goal", "ego"}))
    outs = sim.run(lambda s, o: s.expert_actions())
    s = summarize(outs, rules, "real", "expert")
    assert s["sr"] == 1.0 and s["collision_rate"] == 0.0, [o.to_dict() for o in outs if not o.success]
    assert all(o.log_inconsistent == 0 for o in outs)


def test_label_replay_error_on_real_logs(real_episodes):
    # open-loop replay of frames.steer_rad / speed_cmd_mps to the last frame (labels are derived
    # from the lightly smoothed path, so pose jitter does not ask for impossible accelerations)
    rules = load_rules()
    sim = BatchRollout(real_episodes, rules, frozenset())
    final = []
    for sc in sim.scenes:
        lab = sc.labels
        tr = bicycle.replay(*sc.ego_log[0], lab[:-1, 0], lab[:-1, 1] * rules.rollout.v_max_mps, sc.wheelbase_m,
                            rules.rollout)
        final.append(float(np.hypot(*(tr[-1, :2] - sc.ego_log[-1, :2]))))
    assert max(final) < 0.5 and np.mean(final) < 0.1, final


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_bev_at_the_logged_pose_equals_the_stored_crop(real_episodes, version):
    from mdnex import constants as C

    rules = load_rules(version)
    # v2 redraws the route layer from the navigation route; every other layer is the stored one
    layers = [k for k, name in enumerate(C.BEV_LAYERS) if version == "v1" or name != "route"]
    ep = real_episodes[0]
    sim = BatchRollout([ep], rules, frozenset({"bev"}))
    assert np.array_equal(sim.observations().bev[0][layers], ep.bev([0])[0][layers])
    for _ in range(10):
        sim.step(sim.expert_actions())
    # a pose within millimetres of the log: only single-pixel line edges may differ
    diff = sim.observations().bev[0][layers] != ep.bev([10])[0][layers]
    assert diff.mean() < 0.01
    if version == "v2":   # the route layer follows the lane the log drives in
        route = sim.observations().bev[0][C.BEV_LAYERS.index("route")]
        assert route[100:127, 117:138].any()
