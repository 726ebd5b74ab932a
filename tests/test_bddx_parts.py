"""BDD-X parts: tangent-plane projection, info-file track, synth formats, presets and the data card."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from test_subset_data import make_dataset

import mdnex
from mdnex.converters.bddx.info import course_to_yaw, ego_track, enu_from_geodetic, geodetic_from_enu, read_info
from mdnex.errors import MdnexError
from mdnex.subset.presets import PRESETS, build_preset
from mdnex.synth.run import DEFAULT_FORMATS, SynthConfig, synthesize


def test_enu_projection_round_trips_and_scales():
    lat0, lon0 = 37.8716, -122.2727
    e, n = np.array([0.0, 100.0, -2500.0, 30.0]), np.array([0.0, -40.0, 1800.0, 3000.0])
    lat, lon = geodetic_from_enu(e, n, lat0, lon0)
    e2, n2 = enu_from_geodetic(lat, lon, lat0, lon0)
    assert np.abs(e2 - e).max() < 1e-3 and np.abs(n2 - n).max() < 1e-3
    # one arc-second of latitude is ~30.8 m there
    _, dn = enu_from_geodetic(lat0 + 1 / 3600, lon0, lat0, lon0)
    assert 30.7 < float(dn) < 30.95
    assert np.allclose(course_to_yaw(np.array([0.0, 90.0, 180.0])), [np.pi / 2, 0.0, -np.pi / 2])


def _info(tmp_path: Path, locs: list[dict]) -> Path:
    p = tmp_path / "a.json"
    p.write_text(json.dumps({"startTime": locs[0]["timestamp"], "endTime": locs[-1]["timestamp"], "locations": locs,
                             "gyro": [], "accelerometer": []}))
    return p


def test_track_passes_through_fixes_with_their_heading(tmp_path):
    lat0, lon0 = 40.758, -73.9855
    # eastward at 10 m/s, one fix a second
    lat, lon = geodetic_from_enu(np.arange(6) * 10.0, np.zeros(6), lat0, lon0)
    locs = [{"timestamp": 1_500_000_000_000 + 1000 * k, "latitude": float(lat[k]), "longitude": float(lon[k]),
             "speed": 10.0, "course": 90.0, "accuracy": 5} for k in range(6)]
    info = read_info(_info(tmp_path, locs))
    t = 1_500_000_000_000_000 + np.arange(51) * 100_000
    tr = ego_track(info, t)
    assert tr.inside.all()
    assert np.allclose(tr.x_m, np.arange(51) * 1.0, atol=1e-3) and np.allclose(tr.y_m, 0.0, atol=1e-3)
    assert np.allclose(tr.yaw_rad, 0.0)
    assert not ego_track(info, t + 10_000_000).inside.any()


def test_info_with_one_fix_is_one_line_error(tmp_path):
    p = _info(tmp_path, [{"timestamp": 1, "latitude": 1.0, "longitude": 2.0, "speed": -1, "course": -1}])
    with pytest.raises(MdnexError, match="1 usable locations fixes"):
        read_info(p)
    (tmp_path / "b.json").write_text("{nope")
    with pytest.raises(MdnexError, match="not JSON"):
        read_info(tmp_path / "b.json")


def _tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_bddx_is_opt_in_and_leaves_other_products_unchanged(tmp_path):
    assert DEFAULT_FORMATS == ("nuscenes", "waymo") and SynthConfig().formats == DEFAULT_FORMATS
    a, b = tmp_path / "a", tmp_path / "b"
    synthesize(a, SynthConfig(scenes=1, formats=("nuscenes",), render=False))
    synthesize(b, SynthConfig(scenes=1, formats=("nuscenes", "bddx"), render=False))
    assert _tree(a / "nuscenes") == _tree(b / "nuscenes")
    ma, mb = json.loads((a / "synth.json").read_text()), json.loads((b / "synth.json").read_text())
    assert ma["render"] == mb["render"]
    assert (b / "bddx" / "info").is_dir() and not (b / "bddx" / "videos").exists()  # --no-images: no videos


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    base = tmp_path_factory.mktemp("bddx-presets")
    return base, make_dataset(base / "a", {"nuscenes": 6, "waymo": 5, "bddx": 4}, windows_per_log=3, seed=4)


def test_full_preset_and_its_no_bddx_subset(mixed):
    base, a = mixed
    assert PRESETS["md-nex-outdoor-nw"].ratios == PRESETS["md-nex-outdoor"].ratios
    full = build_preset([a], base / "full", name="md-nex-outdoor")
    nw = build_preset([a], base / "nw", name="md-nex-outdoor-nw")
    assert set(full["sources"]) == {"bddx", "nuscenes", "waymo"} and set(nw["sources"]) == {"nuscenes", "waymo"}
    df_full = mdnex.open_dataset(base / "full").episodes.set_index("episode_id")
    df_nw = mdnex.open_dataset(base / "nw").episodes.set_index("episode_id")
    shared = df_full[df_full.source != "bddx"]
    assert set(shared.index) == set(df_nw.index)
    # the same episodes in the same splits, with the same fingerprints
    assert (shared.loc[df_nw.index, "split"] == df_nw["split"]).all()
    assert (shared.loc[df_nw.index, "fingerprint"] == df_nw["fingerprint"]).all()
    # and the subset does not depend on whether BDD-X clips were among the inputs
    b = make_dataset(base / "b", {"nuscenes": 6, "waymo": 5}, windows_per_log=3, seed=4)
    nw_b = build_preset([b], base / "nw-b", name="md-nex-outdoor-nw")
    assert nw_b["fingerprint"] == nw["fingerprint"]
    card = (base / "full" / "README.md").read_text()
    assert "### Composition (preset `md-nex-outdoor`)" in card
    row = [ln for ln in card.splitlines() if "| reported |" in ln]
    assert row and "10,200" in row[0] and "1,546" in row[0] and "600" in row[0] and "12,346" in row[0]
    built = [ln for ln in card.splitlines() if ln.startswith("| bddx | built |")]
    assert built and built[0].rstrip(" |").endswith(str(int((df_full.source == "bddx").sum())))
    assert "| reported |" in (base / "nw" / "README.md").read_text()
