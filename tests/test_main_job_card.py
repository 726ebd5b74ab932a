"""The shipped data card describes the dataset the main job builds (slow: the whole default world).

``mdnex reproduce`` writes the default synth world, converts it and builds the
``md-nex-outdoor-nw`` preset; its fingerprint and split assignment must equal the ones
``data_cards/md-nex-outdoor-nw/README.md`` states, and those of the full ``md-nex-outdoor`` preset
(with the default world's BDD-X clips) the ones ``data_cards/md-nex-outdoor/README.md`` states.
On a quiet 2-core machine this takes about 3 to 4 minutes. It runs the ``mdnex`` command itself, in a
fresh process, as a user would: there ``mdnex`` loads before numpy and holds its SIMD level (:mod:`mdnex.simd`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

from mdnex.simd import ENV_VAR

CARD = Path(__file__).resolve().parents[1] / "data_cards" / "md-nex-outdoor-nw" / "README.md"
FULL_CARD = CARD.parents[1] / "md-nex-outdoor" / "README.md"


def _front_matter(path: Path) -> dict:
    text = path.read_text()
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def test_main_job_builds_the_dataset_of_the_shipped_card(tmp_path):
    card = _front_matter(CARD)["mdnex"]
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    mdnex = Path(sys.executable).with_name("mdnex")
    proc = subprocess.run([str(mdnex), "reproduce", "--out", str(out), "--models", "random", "-q"], env=env,
                          capture_output=True, text=True, timeout=3600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    manifest = json.loads((out / "datasets" / "md-nex-outdoor-nw" / "mdnex.json").read_text())
    built = _front_matter(out / "datasets" / "md-nex-outdoor-nw" / "README.md")["mdnex"]
    assert manifest["fingerprint"] == card["fingerprint"], "the main job's dataset differs from the shipped card"
    assert built["split_assignment_sha256"] == card["split_assignment_sha256"]
    assert built["episodes"] == card["episodes"]
    # the full benchmark (BDD-X + nuScenes + Waymo) is built beside it, as its own shipped card says
    full = _front_matter(FULL_CARD)["mdnex"]
    built_full = _front_matter(out / "datasets" / "md-nex-outdoor" / "README.md")["mdnex"]
    for key in ("fingerprint", "split_assignment_sha256", "episodes", "splits"):
        assert built_full[key] == full[key], key
    assert "bddx" in built_full["synthetic_sources"]
