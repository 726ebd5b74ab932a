"""Training inputs are the closed loop's inputs: under rules v2 a training sample at a logged pose
sees the same next waypoint and BEV route layer the simulator gives a model at that pose."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from episode_factory import make_episode

import mdnex
from mdnex import constants as C
from mdnex.format.bev import unpack_layers
from mdnex.io.writer import DatasetWriter
from mdnex.metrics.config import metric_config
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.raster.region import build_region
from mdnex.train.data import SampleSpec, build_samples

ROUTE = C.BEV_LAYERS.index("route")


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("nav") / "ds"
    w = DatasetWriter(root, command="test")
    ep = make_episode("ep-0000", n=80, camera=False)
    m = ep.tables["map"].assign(geometry=lambda d: shapely.from_wkb(d["geometry_wkb"]))
    xy = ep.tables["frames"][["x_m", "y_m"]].to_numpy()
    lo, hi = xy.min(0) - 30, xy.max(0) + 30
    ep.region = build_region(m, (lo[0], lo[1], hi[0], hi[1]), route_xy=xy).to_arrays()  # a real raster
    w.write_item("a", [ep])
    w.finalize()
    return mdnex.open_dataset(root)


def test_a_training_sample_sees_what_the_simulator_shows_at_the_logged_pose(ds):
    rules = load_rules()
    ep = ds.episode("ep-0000")
    s = build_samples(ds, ["ep-0000"], SampleSpec(image_px=32, navigation=metric_config(rules)))
    sim = BatchRollout([ep], rules, frozenset({"goal", "bev"}))
    obs = sim.observations(np.array([0]))
    assert np.allclose(s.a["goal"][0], obs.goal[0], atol=1e-4)
    route_train = unpack_layers(s.a["bev_words"][0], len(C.BEV_LAYERS))[ROUTE]
    assert route_train.any() and np.array_equal(route_train, obs.bev[0, ROUTE])


def test_logged_route_inputs_stay_available(ds):
    s = build_samples(ds, ["ep-0000"], SampleSpec(image_px=32))
    fr = ds.episode("ep-0000").frames()
    assert np.allclose(s.a["goal"][:, 0], fr["wp_x_ego_m"].to_numpy(np.float32))
