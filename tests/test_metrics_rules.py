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


# --- typed sections ------------------------------------------------------------------------------

def _typed_equals_yaml(section, node: dict, where: str) -> None:
    """Every field of a typed section equals its YAML value; an omitted key holds the field's default."""
    import dataclasses

    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        key = f"{where}.{f.name}"
        if f.name not in node:
            assert f.default is not dataclasses.MISSING, f"{key} is required but absent from the file"
            assert value == f.default, key
        elif dataclasses.is_dataclass(value):
            _typed_equals_yaml(value, node[f.name], key)
        elif isinstance(value, tuple):
            assert value == tuple(node[f.name]), key
        else:
            assert value == node[f.name] and type(value) is type(node[f.name]), key


@pytest.mark.parametrize("name", ["v1", "v2"])
def test_typed_sections_equal_the_yaml(name):
    from mdnex.metrics.rules import Rules

    text = (RULES_DIR / f"{name}.yaml").read_text()
    raw = yaml.safe_load(text)
    r = load_rules(name)
    import dataclasses

    sections = [f.name for f in dataclasses.fields(Rules) if f.name not in ("version", "hash", "raw", "rollout")]
    for sec in sections:
        if sec in raw:
            _typed_equals_yaml(getattr(r, sec), raw[sec], sec)
        else:
            assert getattr(r, sec) is None, sec
    # every section of the file is typed (a new one needs a field of Rules)
    assert set(raw) - set(sections) == {"name", "version", "rollout"}
    assert vars(r.rollout) == raw["rollout"]
    a = r.actions
    assert (a.latency_budget_s, a.steer_valid_abs_rad, a.range_tolerance) == (1.0, 1.5707963267948966, 1e-6)
    assert (a.speed_norm_min, a.speed_norm_max) == (0.0, 1.0)
    if name == "v1":
        assert r.episode.goal_earliest_before_s == 2.0 and r.episode.goal_stationary_below_m is None
        assert r.query.camera_frames_only_below == 0.9 and r.observations is None and r.navigation is None
    else:
        assert r.episode.goal_earliest_before_s is None and r.episode.goal_stationary_below_m == 5.0
        assert r.query.camera_frames_only_below == 0.0 and r.observations.route == "navigation"
        assert r.navigation.max_heading_deg == 50.0
    assert r.infractions.severity("CONTACT") == "minor" and r.infractions.severity("OFF_ROAD") == "major"
    assert r.infractions.severity("AT_FAULT_COLLISION") == "major"  # none declared


def test_guard_reads_the_typed_actions():
    from mdnex.eval.guard import latency_budget_s, range_tolerance, steer_valid_abs_rad

    for name in ("v1", "v2"):
        r = load_rules(name)
        assert latency_budget_s(r) == r.actions.latency_budget_s == 1.0
        assert steer_valid_abs_rad(r) == r.actions.steer_valid_abs_rad
        assert range_tolerance(r) == r.actions.range_tolerance == 1e-6
        cfg = metric_config(r)
        assert (cfg.latency_budget_s, cfg.steer_valid_abs_rad, cfg.range_tolerance, cfg.speed_norm_max) == \
            (r.actions.latency_budget_s, r.actions.steer_valid_abs_rad, r.actions.range_tolerance, 1.0)


@pytest.mark.parametrize("old, new, needle", [
    ("latency_budget_s: 1.0", "latency_budget_s: -0.5", "actions.latency_budget_s"),
    ("latency_budget_s: 1.0", "latency_budget_s: fast", "actions.latency_budget_s"),
    ("latency_budget_s: 1.0", "latency_budget_s: .nan", "actions.latency_budget_s"),
    ("range_tolerance: 1.0e-6", "range_tolerance: [1]", "actions.range_tolerance"),
    ("steer_valid_abs_rad: 1.5707963267948966", "steer_valid_abs_rad: 0", "actions.steer_valid_abs_rad"),
    ("  latency_budget_s: 1.0", "", "actions.latency_budget_s is missing"),
    ("window_s: 8.0 ", "window_s: eight ", "episode.window_s"),
    ("heading_sectors: 16", "heading_sectors: 16.5", "infractions.wrong_way.heading_sectors"),
    ("ci_level: 0.95", "ci_level: 1.5", "aggregation.ci_level"),
    ("severity: minor", "severity: mild", "infractions.contact.severity"),
])
@pytest.mark.parametrize("name", ["v1", "v2"])
def test_bad_value_is_a_one_line_error_naming_the_key(tmp_path, name, old, new, needle):
    text = (RULES_DIR / f"{name}.yaml").read_text()
    assert old in text
    p = tmp_path / f"{name}-bad.yaml"
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(MdnexError) as e:
        load_rules(str(p))
    assert isinstance(e.value, ValueError)  # callers catching the loader's ValueError still do
    assert "\n" not in str(e.value) and needle in str(e.value) and str(p) in str(e.value)


def test_numeric_strings_still_load(tmp_path):
    """YAML 1.1 reads ``1e-6`` as a string; it was accepted before the sections were typed and still is."""
    p = tmp_path / "v2-exp.yaml"
    p.write_text((RULES_DIR / "v2.yaml").read_text().replace("range_tolerance: 1.0e-6", "range_tolerance: 1e-6"))
    assert load_rules(str(p)).actions.range_tolerance == 1e-6


def test_v2_sections_need_navigation(tmp_path):
    raw = yaml.safe_load((RULES_DIR / "v2.yaml").read_text())
    del raw["navigation"]
    p = tmp_path / "v2-nonav.yaml"
    p.write_text(yaml.safe_dump(raw))
    with pytest.raises(MdnexError, match="navigation is missing"):
        load_rules(str(p))


def test_only_the_loader_reads_raw():
    """Every module reads the typed sections; ``Rules.raw`` is for the loader (and the record) only."""
    import re

    root = Path(__file__).resolve().parents[1]
    loader = root / "metrics" / "rules" / "__init__.py"
    # the parsed YAML as an attribute (``x.raw``, ``getattr(x, "raw")``), not a method such as ``buf.raw()``
    pattern = re.compile(r"\.raw\b(?!\s*\()|getattr\([^,()]+,\s*[\"']raw[\"']")
    found = []
    for top in ("mdnex", "converters", "metrics", "leaderboard", "bench"):
        for f in sorted((root / top).rglob("*.py")):
            rel = f.relative_to(root).as_posix()
            if f == loader:
                continue
            for i, line in enumerate(f.read_text().splitlines(), 1):
                if pattern.search(line):
                    found.append(f"{rel}:{i}: {line.strip()}")
    assert not found, found
