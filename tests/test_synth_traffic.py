"""Road users of the traffic simulation: kinds and sizes, walkers, crossers, and what a run returns."""

from __future__ import annotations

import numpy as np
import pytest

from mdnex.constants import DT_S
from mdnex.synth import movers
from mdnex.synth.movers import KINDS, BoxSize, Crosser, IdmParams, KindSpec, Walker
from mdnex.synth.scenarios import MidblockCrossing
from mdnex.synth.traffic import SimConfig, simulate
from mdnex.synth.world import build_town


def test_kind_sizes_are_drawn_length_width_height_within_range():
    spec = KINDS[movers.KIND_TRUCK]
    size = spec.draw_size(np.random.default_rng(4))
    draws = np.random.default_rng(4).uniform(size=3)
    lo = np.array([spec.length_m[0], spec.width_m[0], spec.height_m[0]])
    hi = np.array([spec.length_m[1], spec.width_m[1], spec.height_m[1]])
    np.testing.assert_allclose([size.length_m, size.width_m, size.height_m], lo + draws * (hi - lo))
    assert spec.vcap_mps == 11.0 and KINDS[movers.KIND_CAR].vcap_mps is None
    with pytest.raises(ValueError):
        KindSpec((2.0, 1.0), (1.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError):
        BoxSize(4.0, 0.0, 1.5)
    with pytest.raises(ValueError):
        IdmParams(a_max_mps2=1.5, decel_comf_mps2=2.0, headway_s=0.0, gap_min_m=2.0)


def test_walker_shuttles_along_its_path_and_turns_round():
    xy = np.stack([np.linspace(0.0, 10.0, 11), np.zeros(11)], axis=1)
    w = Walker(xy_m=xy, s_m=np.linspace(0.0, 10.0, 11), u0=0.0, speed_mps=1.0, size=BoxSize(0.6, 0.6, 1.7))
    x, y, yaw = w.poses(200)
    np.testing.assert_allclose(x[:101], np.arange(101) * DT_S, atol=1e-9)      # out ...
    np.testing.assert_allclose(x[100:200], 10.0 - np.arange(100) * DT_S, atol=1e-9)  # ... and back
    assert np.all(y == 0.0)
    np.testing.assert_allclose(yaw[:100], 0.0, atol=1e-12)
    np.testing.assert_allclose(yaw[101:200], np.pi, atol=1e-12)


def test_crosser_crosses_in_width_over_speed_and_staged_one_stays():
    cw = MidblockCrossing(7, a=np.array([0.0, 0.0]), b=np.array([0.0, 6.0]))
    c = Crosser(crosswalk=cw, speed_mps=1.5, t_ready_s=0.0, at_a=True, size=BoxSize(0.6, 0.6, 1.7), trigger_m=3.0)
    xy, yaw = c.pose()
    assert np.allclose(xy, [0.0, 0.0]) and np.isclose(yaw, np.pi / 2)
    c.crossing = True
    steps = 0
    while c.crossing:
        c.advance(5.0)
        steps += 1
    assert steps == int(np.ceil(6.0 / (1.5 * DT_S) - 1e-9))
    assert not c.at_a and c.u == 0.0 and c.t_ready_s == np.inf and c.trigger_m is None
    xy, yaw = c.pose()
    assert np.allclose(xy, [0.0, 6.0]) and np.isclose(yaw, -np.pi / 2)
    with pytest.raises(ValueError):
        Crosser(crosswalk=cw, speed_mps=0.0, t_ready_s=0.0, at_a=True, size=BoxSize(0.6, 0.6, 1.7))


def test_simulation_is_deterministic_and_tracks_follow_the_kind_table():
    town = build_town("boston-seaport", 2)
    cfg = SimConfig(duration_s=6.0, warmup_s=2.0, slack_s=2.0, min_travel_m=5.0, n_vehicles=12, n_walkers=4,
                    n_crossers=3)
    a = simulate(town, cfg, 5, 2.588)
    b = simulate(town, cfg, 5, 2.588)
    assert len(a.ego.t_s) == 61 and len(a.tracks) == len(b.tracks)
    for ta, tb in zip(a.tracks, b.tracks):
        assert ta.kind == tb.kind and ta.length_m == tb.length_m
        assert np.array_equal(ta.x, tb.x) and np.array_equal(ta.yaw, tb.yaw) and np.array_equal(ta.valid, tb.valid)
        spec = KINDS[ta.kind]
        assert spec.length_m[0] <= ta.length_m <= spec.length_m[1]
        assert spec.height_m[0] <= ta.height_m <= spec.height_m[1]
        if ta.parked:
            assert ta.kind == movers.KIND_CAR and np.all(ta.speed == 0.0) and ta.valid.all()
        assert np.all(np.abs(ta.yaw) <= np.pi)
    kinds = [t.kind for t in a.tracks]
    assert set(kinds) <= set(movers.VEHICLE_KINDS) | {movers.KIND_PEDESTRIAN}
    assert 4 <= kinds.count(movers.KIND_PEDESTRIAN) <= 4 + 3     # the walkers, then up to n_crossers crossers
    assert np.array_equal(a.ego.x, b.ego.x) and a.ego.reason == b.ego.reason
