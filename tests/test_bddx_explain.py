"""BDD-X explanation supervision: open-loop XYZ-Drive on map-less episodes with explanation scores, and
``mdnex train --explanations-from`` with its lineage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from episode_factory import write_dataset

import mdnex
from mdnex import constants as C
from mdnex.cli import main
from mdnex.converters.bddx.convert import Inputs, convert_bddx
from mdnex.errors import MdnexError
from mdnex.synth.run import SynthConfig, synthesize


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def bddx_ds(tmp_path_factory) -> Path:
    """Two short synthetic BDD-X clips, one in train and one in test, one 3 s window each."""
    out = tmp_path_factory.mktemp("bddx-expl")
    synthesize(out / "raw", SynthConfig(scenes=2, seed=3, segment_s=6.0, formats=("bddx",)))
    raw = out / "raw" / "bddx"
    vids = sorted(ln.split("_", 1)[1] for s in ("train", "val", "test")
                  for ln in (raw / f"{s}.txt").read_text().split())
    assert len(vids) == 2
    (raw / "train.txt").write_text(f"1_{vids[0]}\n")
    (raw / "val.txt").write_text("")
    (raw / "test.txt").write_text(f"2_{vids[1]}\n")
    s = convert_bddx(Inputs(str(raw / "BDD-X-Annotations_v1.csv"), str(raw / "videos"), str(raw / "info"), str(raw)),
                     out / "ds", window_s=3.0, stride_s=30.0)
    assert s.details.episode_records == 2 and not s.failed
    return out / "ds"


def _split_ids(ds, split):
    return sorted(ds.episodes.loc[ds.episodes["split"] == split, "episode_id"])


def test_mapless_logged_observations_get_the_no_map_crop_and_a_goal(bddx_ds):
    from mdnex.eval.episodes import load_logged, logged_observations

    ds = mdnex.open_dataset(bddx_ds)
    ep = ds.episode(_split_ids(ds, "test")[0])
    assert ep.lineage["has_map"] is False and ep.table("bev").num_rows == 0
    inputs = frozenset({"camera", "bev", "goal", "ego"})
    lg = load_logged(ep, inputs)
    assert not lg.has_map and lg.bev_blobs is None
    obs = logged_observations([lg, lg], [0, 5], inputs, len(C.BEV_LAYERS))
    assert obs.bev.shape == (2, len(C.BEV_LAYERS), C.BEV_SIZE_PX, C.BEV_SIZE_PX) and not obs.bev.any()
    assert np.isfinite(obs.goal).all() and obs.goal[0, 0] > 0          # the logged route's next waypoint
    assert all(j is not None for j in obs.camera_jpeg)


def test_a_map_episode_without_a_crop_is_still_an_error(tmp_path):
    from mdnex.eval.episodes import load_logged, logged_observations

    ds = mdnex.open_dataset(write_dataset(tmp_path / "ds", 1, 20))
    lg = load_logged(ds.episode("ep-0000"), frozenset({"bev"}))
    assert lg.has_map
    lg.bev_blobs.pop(3)
    with pytest.raises(MdnexError, match="episode ep-0000 frame 3: no stored BEV crop"):
        logged_observations([lg], [3], frozenset({"bev"}), len(C.BEV_LAYERS))


def test_open_loop_xyz_drive_on_the_bddx_test_split_reports_explanation_scores(bddx_ds, tmp_path):
    r = run("evaluate", bddx_ds, "--model", "xyz-drive", "--mode", "open-loop", "--split", "test",
            "--out", tmp_path / "ol", "-q")
    assert r.exit_code == 0, r.output
    summ = json.loads((tmp_path / "ol" / "summary.json").read_text())
    assert summ["episodes_ok"] == 1 and summ["split"] == "test"
    ex = summ["explanations"]
    assert ex["n_with_reference"] > 0 and ex["with_explanation"] == ex["queries"] > 0
    assert 0 <= ex["bleu4"] <= 1 and 0 <= ex["rouge_l"] <= 1 and 0 <= ex["consistency"] <= 1
    # closed loop still refuses the map-less episodes
    r = run("evaluate", bddx_ds, "--model", "xyz-drive", "--split", "test", "--out", tmp_path / "cl", "-q")
    assert r.exit_code == 2 and "have no map" in r.output.strip().splitlines()[-1]


def test_explanation_samples_are_referenced_frames_with_zero_bev(bddx_ds):
    from mdnex.train.bddx import explanation_samples
    from mdnex.train.data import SampleSpec

    ds = mdnex.open_dataset(bddx_ds)
    xs, lin = explanation_samples(bddx_ds, SampleSpec(image_px=32))
    assert lin["train_episode_ids"] == _split_ids(ds, "train") and lin["dataset_fingerprint"] == ds.fingerprint
    assert len(xs) == lin["samples"] > 0 and xs.has_reference.all() and not xs.a["bev_words"].any()
    assert (xs.a["next"] == -1).all()
    ep = ds.episode(lin["train_episode_ids"][0])
    ex = ep.explanations()
    for i in (0, len(xs) - 1):
        f = int(xs.a["frame_index"][i])
        refs = [f"{r.action} {r.justification}" for r in ex.itertuples() if r.start_frame <= f <= r.end_frame]
        assert xs.texts[i] in refs


def test_train_with_explanations_from_records_the_bddx_lineage(bddx_ds, tmp_path):
    main_ds = write_dataset(tmp_path / "main", 1, 30)
    ck = tmp_path / "ck.safetensors"
    r = run("train", main_ds, "--split", "all", "--explanations-from", bddx_ds, "--max-steps", 2,
            "--batch-size", 4, "--out", ck, "-q")
    assert r.exit_code == 0, r.output
    side = json.loads(ck.with_suffix(".json").read_text())
    ds = mdnex.open_dataset(bddx_ds)
    x = side["explanations_from"]
    assert x["dataset_fingerprint"] == ds.fingerprint and x["split"] == "train"
    assert x["train_episode_ids"] == _split_ids(ds, "train") and x["samples"] > 0
    assert side["train_episode_ids"] == ["ep-0000"]
    assert all(np.isfinite(h["explain_bddx"]) and h["explain_bddx"] > 0 for h in side["history"])
    # the BDD-X training episode counts as seen: evaluating its split is refused as overlap
    r = run("evaluate", bddx_ds, "--model", "xyz-drive", "--checkpoint", ck, "--mode", "open-loop",
            "--split", "train", "--out", tmp_path / "ol", "-q")
    assert r.exit_code == 2 and "was trained on 1 of the 1 episodes" in r.output


def test_explanations_from_a_dataset_without_mapless_episodes_is_one_line(tmp_path):
    main_ds = write_dataset(tmp_path / "main", 1, 30)
    r = run("train", main_ds, "--split", "all", "--explanations-from", main_ds, "--max-steps", 1,
            "--batch-size", 4, "--out", tmp_path / "ck.safetensors", "-q")
    assert r.exit_code != 0
    line = r.output.strip().splitlines()[-1]
    assert line.startswith("error: ") and "no map-less episodes with explanations" in line
