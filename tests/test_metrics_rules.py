"""The rules file: hash, typed thresholds, malformed files, and docs/benchmark.md agreeing with it."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import yaml

from mdnex.errors import MdnexError
from mdnex.metrics.config import INFRACTIONS, metric_config
from mdnex.metrics.rules import RULES_DIR, load_rules

DOC = (Path(__file__).resolve().parents[1] / "docs" / "benchmark.md").read_text()


@pytest.mark.parametrize("name, version", [("v1", "1.0.0"), ("v2", "2.0.0")])
def test_hash_is_the_file_sha256(name, version):
    r = load_rules(name)
    assert r.version == version
    assert r.hash == hashlib.sha256((RULES_DIR / f"{name}.yaml").read_bytes()).hexdigest()


def test_v2_is_the_default():
    assert load_rules().version == "2.0.0"


def test_typed_thresholds():
    cfg = metric_config(load_rules())
    assert cfg.window_s == 8.0 and cfg.stride_s == 2.0 and cfg.goal_lead_s == 2.0
    assert cfg.off_road_m == 0.3 and cfg.overspeed_margin_mps == 2.23 and cfg.off_route_m == 5.0
    assert cfg.wrong_way_window_steps == 10 and cfg.wrong_way_minor_m == 2.0 and cfg.wrong_way_major_m == 6.0
    assert set(cfg.collision_rate_counts) <= set(INFRACTIONS)


def test_malformed_rules_are_one_line_errors(tmp_path):
    raw = yaml.safe_load((RULES_DIR / "v1.yaml").read_text())
    del raw["infractions"]["off_road"]
    p = tmp_path / "broken.yaml"
    p.write_text(yaml.safe_dump(raw))
    with pytest.raises(MdnexError) as e:
        metric_config(load_rules(str(p)))
    assert "\n" not in str(e.value) and "off_road" in str(e.value)
    raw = yaml.safe_load((RULES_DIR / "v1.yaml").read_text())
    raw["collision_rate"]["counts"] = ["CONTACT", "HONKING"]
    p2 = tmp_path / "unknown.yaml"
    p2.write_text(yaml.safe_dump(raw))
    with pytest.raises(MdnexError):
        metric_config(load_rules(str(p2)))


def test_docs_state_the_rules_values():
    for text in ("**8 s**", "**every 2 s**", "0.3 m", "2.23 m/s", "> 5 m", "0.2 (nuPlan)", "1.75 m", "150°",
                 "0.05 m/s", "≥ 2 m minor", "≥ 6 m major", "10,000 resamples", "`max_steer_rad` = 0.6",
                 "30 m/s"):
        assert text in DOC, text
    for name in INFRACTIONS:
        assert f"| {name} |" in DOC, name
