"""Episode format v1: schema round trips, fingerprint determinism, version checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
from episode_factory import make_episode, write_dataset

import mdnex
from mdnex import constants as C
from mdnex import paths
from mdnex.errors import FormatVersionError, MdnexError
from mdnex.io.writer import DatasetWriter


def test_round_trip_tables(tmp_path):
    ep_in = make_episode("ep-a", n=120, seed=1)
    w = DatasetWriter(tmp_path / "ds", command="test")
    w.write_item("a", [ep_in])
    w.finalize()
    ds = mdnex.open_dataset(tmp_path / "ds")
    ep = ds.episode("ep-a")
    fr = ep.frames()
    src = ep_in.tables["frames"]
    for col in ("x_m", "y_m", "yaw_rad", "steer_rad", "speed_norm", "wp_x_ego_m"):
        np.testing.assert_allclose(fr[col].to_numpy(), src[col].to_numpy())
    assert fr["can_speed_mps"].isna().all()  # absent CAN stays null, not zero
    ag = ep.agents()
    assert len(ag) == len(ep_in.tables["agents"]) and set(ag["agent_class"]) == {"vehicle"}
    geo = ep.map_geometries()
    assert geo.loc[geo.layer == "drivable_area", "geometry"].iloc[0].area > 100
    assert isinstance(geo.loc[geo.layer == "lane_centerline", "geometry"].iloc[0], shapely.LineString)
    assert ep.bev([0, 5]).shape == (2, 13, 256, 256)
    assert ep.camera_image(7).shape == (90, 160, 3)
    row = ds.episodes.iloc[0]
    assert row.n_frames == 120 and row.has_camera and not row.has_can
    assert row.route_length_m == pytest.approx(fr["speed_mps"].iloc[1:-1].mean() * 11.9, rel=0.05)
    assert ep.vehicle.wheelbase_m == pytest.approx(2.588)
    assert ep.camera_calibration.width_px == 160
    # column projection reads only what is asked for
    assert list(ep.frames(["x_m"]).columns) == ["x_m"]


def test_fingerprint_is_deterministic_and_content_sensitive(tmp_path):
    a = write_dataset(tmp_path / "a", 2)
    b = write_dataset(tmp_path / "b", 2)
    fa, fb = mdnex.open_dataset(a).fingerprint, mdnex.open_dataset(b).fingerprint
    assert fa == fb
    ep = make_episode("ep-0000", seed=0)
    ep.tables["frames"].loc[3, "x_m"] += 0.001
    w = DatasetWriter(b, command="test")
    w.write_item("item-0", [ep])
    w.finalize()
    assert mdnex.open_dataset(b).fingerprint != fa


def test_newer_major_version_is_refused(tmp_path):
    root = write_dataset(tmp_path / "ds", 1)
    m = json.loads((root / paths.MANIFEST).read_text())
    m["format_version"] = "2.0.0"
    (root / paths.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(FormatVersionError) as e:
        mdnex.open_dataset(root)
    assert "2.0.0" in str(e.value) and C.FORMAT_VERSION in str(e.value) and "\n" not in str(e.value)


def test_a_1_0_dataset_reads_with_unlabelled_scenarios(tmp_path):
    """Format 1.1 added the episodes' ``scenario`` column; a 1.0 dataset reads as unlabelled."""
    import pyarrow.parquet as pq

    root = write_dataset(tmp_path / "ds", 2)
    table = pq.read_table(root / paths.EPISODES_TABLE)
    pq.write_table(table.drop(["scenario"]), root / paths.EPISODES_TABLE)
    m = json.loads((root / paths.MANIFEST).read_text())
    m["format_version"] = "1.0.0"
    (root / paths.MANIFEST).write_text(json.dumps(m))
    eps = mdnex.open_dataset(root).episodes
    assert list(eps["scenario"]) == [C.SCENARIO_UNLABELLED] * 2


def test_bad_records_are_rejected(tmp_path):
    from mdnex.format.records import VehicleSpec

    with pytest.raises(ValueError, match="swapped"):
        VehicleSpec(length_m=1.73, width_m=4.08)
    ep = make_episode("ep-x")
    ep.tables["frames"]["bogus"] = 1
    with pytest.raises(ValueError, match="unknown columns"):
        DatasetWriter(tmp_path / "ds", command="t").write_item("x", [ep])


def test_unknown_episode_is_one_line_error(tiny_dataset):
    with pytest.raises(MdnexError, match="unknown episode"):
        mdnex.open_dataset(tiny_dataset).episode("nope")
