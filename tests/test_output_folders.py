"""No command writes into someone else's folder: outputs that are an input, lie inside one, or are
non-empty folders mdnex did not make are refused with one line, and no pre-existing file changes."""

from __future__ import annotations

from pathlib import Path

import pytest
from chaos import tree_hashes
from click.testing import CliRunner
from episode_factory import write_dataset

from mdnex import paths
from mdnex.cli import main

pytestmark = pytest.mark.chaos


def _refused(argv: list[str], watched: Path, needle: str) -> None:
    before = tree_hashes(watched)
    r = CliRunner().invoke(main, argv)
    assert r.exit_code != 0, r.output
    assert "Traceback" not in r.output and needle in r.output, r.output
    assert len([ln for ln in r.output.strip().splitlines() if ln.strip()]) == 1, r.output
    assert tree_hashes(watched) == before, "a pre-existing file changed"


@pytest.fixture
def user_folder(tmp_path):
    d = tmp_path / "mine"
    (d / "episodes").mkdir(parents=True)
    (d / "README.md").write_text("my notes\n")
    (d / "episodes" / "keep.txt").write_text("mine\n")
    return d


@pytest.fixture(scope="module")
def nus_root(tmp_path_factory):
    from mdnex.synth.run import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("raw")
    synthesize(out, SynthConfig(scenes=1, seed=2, formats=("nuscenes",), render=False, segment_s=6.0))
    return out / "nuscenes"


def test_convert_into_a_foreign_folder_is_refused(nus_root, user_folder):
    argv = ["convert", "nuscenes", "--dataroot", str(nus_root), "--version", "v1.0-synth", "--out", str(user_folder),
            "-q"]
    _refused(argv, user_folder, "not made by mdnex")


def test_convert_into_the_dataroot_is_refused(nus_root):
    for out in (nus_root, nus_root / "ds"):
        _refused(["convert", "nuscenes", "--dataroot", str(nus_root), "--version", "v1.0-synth", "--out", str(out),
                  "-q"], nus_root, "input")


def test_convert_with_force_keeps_foreign_files(nus_root, user_folder):
    r = CliRunner().invoke(main, ["convert", "nuscenes", "--dataroot", str(nus_root), "--version", "v1.0-synth",
                                  "--out", str(user_folder), "--force", "-q"])
    assert r.exit_code == 0, r.output
    assert (user_folder / "episodes" / "keep.txt").read_text() == "mine\n"
    assert (user_folder / paths.MANIFEST).exists()


def test_waymo_output_inside_its_input_folder_is_refused(tmp_path):
    src = tmp_path / "records"
    src.mkdir()
    (src / "a.tfrecord").write_bytes(b"")
    _refused(["convert", "waymo", "--input", str(src), "--out", str(src), "-q"], src, "input")
    _refused(["convert", "waymo", "--input", str(src), "--out", str(src / "ds"), "-q"], src, "input")


def test_evaluate_into_its_dataset_is_refused(tmp_path):
    ds = write_dataset(tmp_path / "ds", 1)
    _refused(["evaluate", str(ds), "--model", "expert", "--out", str(ds), "-q"], ds, "input")


def test_evaluate_into_a_foreign_folder_is_refused(tmp_path, user_folder):
    ds = write_dataset(tmp_path / "ds", 1)
    _refused(["evaluate", str(ds), "--model", "expert", "--out", str(user_folder), "-q"], user_folder,
             "not made by mdnex")


def test_synth_into_a_foreign_folder_is_refused(user_folder):
    _refused(["synth", "--out", str(user_folder), "--scenes", "1", "-q"], user_folder, "not made by mdnex")


def test_train_into_a_foreign_folder_or_its_dataset_is_refused(tmp_path, user_folder):
    ds = write_dataset(tmp_path / "ds", 1)
    _refused(["train", str(ds), "--max-steps", "1", "--out", str(user_folder), "-q"], user_folder, "not made by mdnex")
    _refused(["train", str(ds), "--max-steps", "1", "--out", str(ds / "ckpt"), "-q"], ds, "input")
    _refused(["train", str(ds), "--max-steps", "1", "--out", str(ds / "x.safetensors"), "-q"], ds, "inside the dataset")


def test_reproduce_into_a_foreign_folder_is_refused(user_folder):
    _refused(["reproduce", "--out", str(user_folder), "--scenes", "1", "-q"], user_folder, "not made by mdnex")


def test_export_mcap_over_a_dataset_file_is_refused(tmp_path):
    ds = write_dataset(tmp_path / "ds", 1)
    _refused(["export-mcap", str(ds), "--episode", "ep-0000", "--out", str(ds / paths.EPISODES_TABLE)], ds, "input")
    other = tmp_path / "notes.txt"
    other.write_text("mine\n")
    _refused(["export-mcap", str(ds), "--episode", "ep-0000", "--out", str(other)], tmp_path / "ds", "not an MCAP")
    assert other.read_text() == "mine\n"


def test_a_rerun_with_other_windows_is_refused(nus_root, tmp_path):
    out = tmp_path / "ds"
    base = ["convert", "nuscenes", "--dataroot", str(nus_root), "--version", "v1.0-synth", "--out", str(out), "-q"]
    r = CliRunner().invoke(main, base + ["--window-s", "4"])
    assert r.exit_code == 0, r.output
    _refused(base + ["--window-s", "2"], out, "window_s=4.0 (now 2.0)")
    r = CliRunner().invoke(main, base + ["--window-s", "4"])   # the same parameters resume
    assert r.exit_code == 0 and "1 already done" in r.output, r.output


def test_a_second_writer_is_told_who_holds_the_folder(nus_root, tmp_path):
    from mdnex.io.writer import DatasetWriter

    out = tmp_path / "ds"
    holder = DatasetWriter(out, "mdnex convert nuscenes (first)",
                           params={"converter": "nuscenes", "version": "v1.0-synth", "window_s": None,
                                   "stride_s": None})
    with holder.exclusive():
        r = CliRunner().invoke(main, ["convert", "nuscenes", "--dataroot", str(nus_root), "--version", "v1.0-synth",
                                      "--out", str(out), "-q"])
        assert r.exit_code == 2 and "is being written by pid" in r.output and "(first)" in r.output, r.output
    r = CliRunner().invoke(main, ["convert", "nuscenes", "--dataroot", str(nus_root), "--version", "v1.0-synth",
                                  "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
