"""The shipped data card describes the dataset the main job builds (slow: the whole default world).

``mdnex reproduce`` writes the default synth world, converts it and builds the
``md-nex-outdoor-nw`` preset; its fingerprint and split assignment must equal the ones
``data_cards/md-nex-outdoor-nw/README.md`` states. On a quiet 2-core machine this takes
about 2 to 3 minutes.
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from click.testing import CliRunner

from mdnex.cli import main

CARD = Path(__file__).resolve().parents[1] / "data_cards" / "md-nex-outdoor-nw" / "README.md"


def _front_matter(path: Path) -> dict:
    text = path.read_text()
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def test_main_job_builds_the_dataset_of_the_shipped_card(tmp_path):
    card = _front_matter(CARD)["mdnex"]
    out = tmp_path / "run"
    res = CliRunner().invoke(main, ["reproduce", "--out", str(out), "--models", "random", "-q"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "datasets" / "md-nex-outdoor-nw" / "mdnex.json").read_text())
    built = _front_matter(out / "datasets" / "md-nex-outdoor-nw" / "README.md")["mdnex"]
    assert manifest["fingerprint"] == card["fingerprint"], "the main job's dataset differs from the shipped card"
    assert built["split_assignment_sha256"] == card["split_assignment_sha256"]
    assert built["episodes"] == card["episodes"]
