"""The HTML report: files, tables, charts, failure browser, and a headless-Chromium render."""

from __future__ import annotations

import re
import subprocess

import cv2
import numpy as np
import pytest
from test_leaderboard_fixtures import make_result

from mdnex.leaderboard.report import write_report
from mdnex.leaderboard.results import load_results


@pytest.fixture
def report(tmp_path):
    from episode_factory import write_dataset

    ds = write_dataset(tmp_path / "ds", n_episodes=3, n_frames=60)
    ids = ["ep-0000", "ep-0001", "ep-0002"]
    r1 = make_result(tmp_path / "res", "xyz-drive", [1, 0, 1], collision=[0, 1, 0], episode_ids=ids,
                     infraction_name="OFF_ROAD", logs=["log-0", "log-1", "log-2"])
    r2 = make_result(tmp_path / "res", "pure-pursuit", [0, 0, 1], episode_ids=ids, infraction_name="OFF_ROUTE",
                     logs=["log-0", "log-1", "log-2"])
    paths = write_report(load_results([r1, r2]), tmp_path / "report", data=ds)
    return tmp_path / "report", paths


def test_report_files(report):
    out, paths = report
    html = paths.index.read_text()
    assert html.count("<table") >= 3 and "PhysNav-DG" in html and "reported" in html
    assert "Results per source (measured)" in html and "<td>nuscenes</td>" in html
    for name in ("sr", "spl", "collision_rate", "infractions", "per_source_sr"):
        img = cv2.imread(str(out / "img" / f"{name}.png"))
        assert img is not None and img.std() > 5, name
        assert f"img/{name}.png" in html
    fail = paths.failures.read_text()
    # 1 failure of xyz-drive + 2 of pure-pursuit, each with path, camera and BEV
    assert fail.count("class='fail'") == 3
    assert "OFF_ROAD" in fail and "OFF_ROUTE" in fail and "xyz-drive keeps its lane" in fail
    srcs = re.findall(r"<img src='([^']+)'", fail)
    assert len(srcs) == 9
    for s in srcs:
        assert (out / s).is_file() and cv2.imread(str(out / s)) is not None
    traj = cv2.imread(str(out / "failures" / "xyz-drive" / "ep-0001_traj.png"))
    # the infraction cross is drawn in pure red
    assert ((traj[:, :, 2] > 200) & (traj[:, :, 1] < 30) & (traj[:, :, 0] < 30)).sum() > 20


def test_report_without_dataset(tmp_path):
    r = make_result(tmp_path, "m", [1, 0, 0])
    paths = write_report(load_results([r]), tmp_path / "rep")
    fail = paths.failures.read_text()
    assert "no dataset given" in fail and fail.count("class='fail'") == 2


def test_report_in_headless_chromium(report, tmp_path, chromium):
    out, paths = report
    flags = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             f"--user-data-dir={tmp_path / 'chrome-profile'}"]
    dom = subprocess.run(flags + ["--dump-dom", paths.index.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-500:]
    assert dom.stdout.count("<table") >= 2 and "PhysNav-DG" in dom.stdout and dom.stdout.count("<img") >= 5
    shot = tmp_path / "shot.png"
    run = subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1280,2000", paths.index.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and shot.exists(), run.stderr[-500:]
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1280)
    # not blank: text, table borders and chart colours give many distinct pixel values
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
