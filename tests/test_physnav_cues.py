"""PhysNav-DG's semantic branch: cue labels, the cue model's checkpoint, training through ``mdnex train``."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from click.testing import CliRunner

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.models.baselines.tracking import DenseRoute
from mdnex.models.cues import CueConfig, CueNet, Cues, cue_image, load_cue_checkpoint, save_cue_checkpoint
from mdnex.sim.observation import AGENT_OBS_FIELDS
from mdnex.train.cues import cue_labels

SMALL = CueConfig(width_px=64, height_px=48, channels=(4, 8))


def _straight_route(length_m: float = 100.0) -> DenseRoute:
    xs = np.arange(10.0, length_m + 1, 10.0)
    route = pd.DataFrame({"waypoint_index": np.arange(len(xs)), "x_m": xs, "y_m": 0.0, "yaw_rad": 0.0,
                          "station_m": xs, "is_goal": np.arange(len(xs)) == len(xs) - 1})
    return DenseRoute.from_route(route)


def _agent(x, y, cls="vehicle", length=4.5):
    row = np.full(len(AGENT_OBS_FIELDS), 0.0, np.float32)
    row[[0, 1, 3, 4, 7]] = (x, y, length, 2.0, C.AGENT_CLASSES.index(cls))
    return row


def test_cue_labels_take_the_nearest_light_and_road_users_in_the_corridor():
    route = _straight_route()
    red = C.SIGNAL_STATES.index("red")
    signals = np.array([[12.0, np.nan, np.nan, red], [60.0, np.nan, np.nan, C.SIGNAL_STATES.index("green")]],
                       np.float32)
    agents = np.stack([_agent(25.0, 0.5), _agent(15.0, 6.0), _agent(12.0, 1.5, "pedestrian", 0.6)])
    lab, station = cue_labels(np.array([0.0, 0.0, 0.0]), agents, signals, route, front_m=3.8)
    assert station == pytest.approx(0.0, abs=0.5)
    assert lab[0] == 1 and lab[1] == pytest.approx(12.0 - 3.8)
    # the parked car 6 m to the side is not in the path; the one 0.5 m off the centreline is
    assert lab[2] == 1 and lab[3] == pytest.approx(25.0 - 3.8 - 2.25, abs=0.6)
    assert lab[4] == 1 and lab[5] == pytest.approx(12.0 - 3.8 - 0.3, abs=0.6)
    green_only = signals[1:]
    lab, _ = cue_labels(np.array([0.0, 0.0, 0.0]), agents[1:2], green_only, route, front_m=3.8)
    assert lab[0] == 0 and np.isnan(lab[1]) and lab[2] == 0 and lab[4] == 0


def test_cue_checkpoint_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(0)
    model = CueNet(SMALL).eval()
    path = save_cue_checkpoint(tmp_path / "c.safetensors", model, {"lineage": {"train_episode_ids": ["a"]}})
    again, side = load_cue_checkpoint(path)
    x = torch.randint(0, 255, (2, 3, SMALL.height_px, SMALL.width_px), dtype=torch.uint8)
    with torch.no_grad():
        np.testing.assert_array_equal(model(x).numpy(), again(x).numpy())
    assert side["lineage"]["train_episode_ids"] == ["a"] and again.cfg == SMALL
    c = Cues.from_output(again(x))
    assert ((0 <= c.p_red) & (c.p_red <= 1)).all() and ((0 <= c.vru_gap_m) & (c.vru_gap_m <= 40)).all()
    (tmp_path / "c.json").write_text(json.dumps({**side, "format": "other"}))
    with pytest.raises(MdnexError, match="not a cue checkpoint"):
        load_cue_checkpoint(path)
    with pytest.raises(MdnexError, match="not found"):
        load_cue_checkpoint(tmp_path / "missing.safetensors")
    assert cue_image(None, SMALL).shape == (3, 48, 64) and cue_image(b"not a jpeg", SMALL).max() == 0


@pytest.fixture(scope="module")
def camera_world(tmp_path_factory):
    from mdnex.converters.waymo.convert import convert_waymo
    from mdnex.synth.run import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("cues")
    synthesize(root / "raw", SynthConfig(scenes=1, seed=3, segment_s=6.0, scenario_s=2.0))
    convert_waymo([str(root / "raw" / "waymo")], root / "ds")
    return root / "ds"


def test_mdnex_train_physnav_dg_trains_the_cue_model(camera_world, tmp_path):
    from mdnex.cli import main
    from mdnex.models.baselines.physnav_dg import PhysNavDGModel

    out = tmp_path / "cues.safetensors"
    res = CliRunner().invoke(main, ["train", str(camera_world), "--model", "physnav-dg", "--split", "all",
                                    "--max-steps", "3", "--batch-size", "4", "--frame-stride", "5",
                                    "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    model, side = load_cue_checkpoint(out)
    assert side["label_counts"]["samples"] > 0 and side["options"]["steps"] == 3
    assert side["lineage"]["dataset_fingerprint"] and side["lineage"]["train_episode_ids"]
    plugin = PhysNavDGModel(checkpoint=str(out))
    assert plugin.training_lineage() == side["lineage"]
