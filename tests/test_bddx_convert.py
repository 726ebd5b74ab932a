"""BDD-X: the converter on synthetic clips (full episodes), bad input, resume, evaluation limits."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

import mdnex
from mdnex.cli import main
from mdnex.converters.bddx.convert import ANNOTATIONS_TABLE, Inputs, convert_bddx, maneuver_of
from mdnex.errors import MdnexError
from mdnex.synth.run import SynthConfig, synthesize

N_CLIPS = 2


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bddx-raw")
    synthesize(out, SynthConfig(scenes=N_CLIPS, seed=3, formats=("bddx",)))
    return out / "bddx"


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("bddx-ds") / "ds"
    s = convert_bddx(Inputs(str(raw / "BDD-X-Annotations_v1.csv"), str(raw / "videos"), str(raw / "info"),
                            str(raw)), out)
    return out, s


def _csv_rows(path: Path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


def test_synth_clip_files_follow_the_bddx_and_bdd100k_layouts(raw):
    rows = _csv_rows(raw / "BDD-X-Annotations_v1.csv")
    assert rows[0][:5] == ["Input.Video", "Answer.1start", "Answer.1end", "Answer.1action", "Answer.1justification"]
    assert len(rows[0]) == 61 and rows[0][-1] == "Answer.15justification"
    assert (raw / "BDD-X-Annotations_v1.csv").read_bytes().count(b"\r\n") == N_CLIPS + 1
    vids = sorted(Path(r[0]).stem for r in rows[1:])
    assert sorted(p.stem for p in (raw / "videos").glob("*.mov")) == vids
    listed = [ln.split("_", 1)[1] for s in ("train", "val", "test")
              for ln in (raw / f"{s}.txt").read_text().split()]
    assert sorted(listed) == vids
    info = json.loads((raw / "info" / f"{vids[0]}.json").read_text())
    assert {"startTime", "endTime", "rideID", "locations", "gps", "gyro", "accelerometer"} <= set(info)
    loc = info["locations"][0]
    assert {"timestamp", "latitude", "longitude", "speed", "course", "accuracy"} <= set(loc)
    assert info["endTime"] - info["startTime"] == 20_000 and len(info["locations"]) == 21
    # action text comes from the expert's behaviour and its cause
    texts = [c for r in rows[1:] for c in r[3::4] if c]
    assert texts and all(t.startswith("The car") for t in texts)
    whys = [c for r in rows[1:] for c in r[4::4] if c]
    assert all(w.startswith(("because", "since")) for w in whys)


def test_synth_clips_convert_into_full_mapless_episodes(converted, raw):
    out, s = converted
    assert s.details.episode_records == N_CLIPS and s.details.annotation_only == 0 and not s.failed
    ds = mdnex.open_dataset(out)
    df = ds.episodes
    assert set(df["source"]) == {"bddx"} and len(df) == N_CLIPS
    assert df["has_camera"].all() and df["has_explanations"].all()
    for eid in df["episode_id"]:
        ep = ds.episode(eid)
        lin = ep.lineage
        assert lin["has_map"] is False and lin["projection"]["kind"] == "enu-tangent-plane"
        fr = ep.frames()
        assert len(fr) == 200 and fr["has_image"].all()
        assert ep.table("bev").num_rows == 0 and ep.table("map").num_rows == 0  # absent, not blank
        assert not (ep.dir / "region.npz").exists()
        img = ep.camera_image(5)
        assert img.shape[:2] == (360, 640)
        off = fr["image_offset_us"].to_numpy(float)
        assert np.abs(off).max() <= 50_000
        ex = ep.explanations()
        assert len(ex) >= 1 and ex["action"].str.startswith("The car").all()
        assert ex["maneuver"].isin(["stop", "slow", "accelerate", "cruise", "turn_left", "turn_right",
                                    "lane_change_left", "lane_change_right", ""]).all()
    from mdnex.io.validate import validate_dataset
    assert not validate_dataset(out)


def test_ego_track_matches_the_synth_world(converted, raw):
    """The tangent-plane track from the info file is the simulated ego path (up to the frame change)."""
    from mdnex.synth import bddx_writer
    from mdnex.synth.scene import generate, town_for
    from mdnex.synth.snapshot import ego_pose

    out, _ = converted
    ds = mdnex.open_dataset(out)
    specs = bddx_writer.scene_specs(N_CLIPS, 3, SynthConfig().segment_s)
    by_vid = {bddx_writer.video_id(3, sp.name): sp for sp in specs}
    for eid, vid in zip(ds.episodes["episode_id"], ds.episodes["log_id"]):
        sp = by_vid[vid]
        g = generate(sp, town_for(sp.location, 3), bddx_writer.WHEELBASE_M)
        fr = ds.episode(eid).frames()
        t = (fr["timestamp_us"].to_numpy() - fr["timestamp_us"].iloc[0]) / 1e6
        x, y, yaw, v = ego_pose(g.sim, t)
        c, s0 = np.cos(yaw[0]), np.sin(yaw[0])
        lx, ly = c * (x - x[0]) + s0 * (y - y[0]), -s0 * (x - x[0]) + c * (y - y[0])
        err = np.hypot(fr["x_m"].to_numpy() - lx, fr["y_m"].to_numpy() - ly)
        assert err.max() < 0.5, err.max()
        assert np.abs(fr["speed_mps"].to_numpy() - v)[5:-5].mean() < 0.3


def test_closed_loop_refuses_mapless_episodes_open_loop_and_explanations_work(converted, tmp_path):
    out, _ = converted
    r = run("evaluate", out, "--model", "expert", "--split", "all", "--out", tmp_path / "cl", "-q")
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert lines[-1].startswith("error: ") and "have no map" in lines[-1] and "Traceback" not in r.output
    from mdnex.eval import EvalConfig, evaluate
    summ = evaluate(out, "pdm-planner", tmp_path / "ol", EvalConfig(split=None, mode="open-loop", quiet=True))
    assert summ["episodes_ok"] == N_CLIPS
    ex = summ["explanations"]
    assert ex["n_with_reference"] > 0 and 0 <= ex["bleu4"] <= 1 and 0 <= ex["rouge_l"] <= 1


def _copy_raw(raw: Path, dst: Path) -> Path:
    shutil.copytree(raw, dst)
    return dst


def test_bad_rows_missing_and_broken_videos_and_rerun(raw, tmp_path):
    src = _copy_raw(raw, tmp_path / "raw")
    rows = _csv_rows(src / "BDD-X-Annotations_v1.csv")
    good = rows[1]
    vid = Path(good[0]).stem
    empty = [""] * 61
    bad_times = list(good)
    bad_times[0] = "videos/0000aaaa-bbbbcccc.mov"           # no such video
    bad_times[1], bad_times[2] = "X", "4"                  # non-numeric start of action 1
    bad_times[5], bad_times[6] = "9", "3"                  # action 2 ends before it starts
    bad_times[11] = ""                                     # action 3 lacks its action text
    broken = list(good)
    broken[0] = "videos/1111aaaa-bbbbcccc.mov"
    (src / "videos" / "1111aaaa-bbbbcccc.mov").write_bytes(b"not a video at all" * 100)
    shutil.copy(src / "info" / f"{vid}.json", src / "info" / "1111aaaa-bbbbcccc.json")
    with open(src / "BDD-X-Annotations_v1.csv", "w", newline="", encoding="utf-8") as f:
        csv.writer(f, lineterminator="\r\n").writerows(rows + [empty, bad_times, empty, broken])
    ds = tmp_path / "ds"
    args = ["convert", "bddx", "--annotations", src / "BDD-X-Annotations_v1.csv", "--videos", src / "videos",
            "--info", src / "info", "--splits", src, "--out", ds, "-q"]
    r = run(*args)
    out = r.output
    assert r.exit_code == 1
    line = N_CLIPS + 3                                      # header, clips, one empty row
    assert f"line {line}, column Answer.1start: time 'X' is not a number" in out
    assert f"line {line}, column Answer.2end: end 3 s is before start 9 s" in out
    assert f"line {line}, column Answer.3action: empty cell" in out
    fails = [ln for ln in out.splitlines() if ln.startswith("failed: ")]
    assert len(fails) == 2
    assert any("0000aaaa-bbbbcccc.mov: video not found" in ln for ln in fails)
    assert any("1111aaaa-bbbbcccc.mov" in ln and "unreadable video" in ln for ln in fails)
    assert "Traceback" not in out
    summary = [ln for ln in out.splitlines() if ln.startswith("bddx: ")][-1]
    assert "(2 empty)" in summary and "1 with empty cells, 1 with a non-numeric time, 1 ending before" in summary
    m = json.loads((ds / "mdnex.json").read_text())
    assert m["counts"]["episodes"] == N_CLIPS and m["bddx"]["empty_rows"] == 2
    assert m["bddx"]["skipped_actions"] == {"cells_empty": 1, "time_not_numeric": 1, "end_before_start": 1}
    ann = pq.read_table(ds / ANNOTATIONS_TABLE).to_pandas()
    only = ann[ann.status == "annotation_only"]
    assert m["bddx"]["annotation_only_records"] == 2
    assert "1111aaaa-bbbbcccc" in set(only["video_id"]) and set(only["video_id"]) <= {"0000aaaa-bbbbcccc",
                                                                                     "1111aaaa-bbbbcccc"}
    assert (ann[ann.status == "episode"]["episode_ids"].map(len) == 1).all()
    # rerun after the missing video turns up: only what failed is converted
    shutil.copy(src / "videos" / f"{vid}.mov", src / "videos" / "0000aaaa-bbbbcccc.mov")
    shutil.copy(src / "info" / f"{vid}.json", src / "info" / "0000aaaa-bbbbcccc.json")
    before = {p: p.stat().st_mtime_ns for p in (ds / "episodes").rglob("*.parquet")}
    s = convert_bddx(Inputs(str(src / "BDD-X-Annotations_v1.csv"), str(src / "videos"), str(src / "info"),
                            str(src)), ds)
    assert s.converted == 1 and s.skipped == N_CLIPS and list(s.failed) == ["1111aaaa-bbbbcccc-l00007"]
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert s.manifest["counts"]["episodes"] == N_CLIPS + 1


def test_without_videos_every_clip_is_annotation_only(raw, tmp_path):
    s = convert_bddx(Inputs(str(raw / "BDD-X-Annotations_v1.csv"), splits=str(raw)), tmp_path / "ds")
    assert s.details.annotation_only == N_CLIPS and s.details.episode_records == 0 and not s.failed
    ann = pq.read_table(tmp_path / "ds" / ANNOTATIONS_TABLE).to_pandas()
    assert len(ann) == s.details.actions and set(ann["reason"]) == {"no --videos folder given"}


def test_maneuver_words():
    assert maneuver_of("The car slows to a stop") == "stop"
    assert maneuver_of("The car turns left") == "turn_left"
    assert maneuver_of("The car merges into the right lane") == "lane_change_right"
    assert maneuver_of("The car accelerates") == "accelerate"
    assert maneuver_of("The car is moving at a steady speed") == "cruise"
    assert maneuver_of("Honk") == ""


def test_unreadable_csv_is_one_line(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("foo,bar\n1,2\n")
    with pytest.raises(MdnexError, match="no Input.Video column"):
        convert_bddx(Inputs(str(p)), tmp_path / "ds")
