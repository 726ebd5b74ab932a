"""Golden fingerprints: a small synth world, converted, must give the recorded bytes on any machine.

Two scenes per product (nuScenes scenes, Waymo Perception segments, WOMD scenarios), camera
images included, cut into the main job's 8 s windows. Every episode fingerprint and every
table digest is compared with ``tests/golden/synth_fingerprints.json``; a mismatch names the
first differing episode and table. The recorded values come from the locked environment
(``requirements.lock``); regenerate them, after a deliberate change of the converters, the
synth world or the locked versions, with::

    python tests/test_golden_fingerprints.py --write
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import mdnex
from mdnex.io.fingerprint import table_digest
from mdnex.paths import EPISODE_TABLES

GOLDEN = Path(__file__).resolve().parent / "golden" / "synth_fingerprints.json"
SCENES = 2


def build(tmp: Path) -> dict:
    """{episode_id: {"fingerprint": ..., "tables": {name: sha256}}} of the small world."""
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.converters.waymo.convert import convert_waymo
    from mdnex.synth.run import SynthConfig, synthesize

    synthesize(tmp / "raw", SynthConfig(scenes=SCENES, seed=0))
    convert_nuscenes(tmp / "raw" / "nuscenes", "v1.0-synth", tmp / "nus", window_s=8.0, stride_s=2.0)
    convert_waymo([str(tmp / "raw" / "waymo")], tmp / "waymo", window_s=8.0, stride_s=2.0)
    out = {}
    for root in (tmp / "nus", tmp / "waymo"):
        for ep in mdnex.open_dataset(root):
            tables = {}
            for name in EPISODE_TABLES:
                h = hashlib.sha256()
                table_digest(h, name, ep.table(name))
                tables[name] = h.hexdigest()
            out[ep.episode_id] = {"fingerprint": ep.meta["fingerprint"], "tables": tables}
    return dict(sorted(out.items()))


def first_difference(got: dict, want: dict) -> str | None:
    """'episode E, table T' of the first mismatch (sorted ids, tables in format order), or None."""
    for eid in sorted(set(got) | set(want)):
        if eid not in got or eid not in want:
            return f"episode {eid} is {'missing' if eid not in got else 'new'}"
        if got[eid]["fingerprint"] != want[eid]["fingerprint"]:
            for name in EPISODE_TABLES:
                if got[eid]["tables"].get(name) != want[eid]["tables"].get(name):
                    return f"episode {eid}, table {name}"
            return f"episode {eid}, episode row or region raster"
    return None


def test_small_synth_world_converts_to_the_recorded_fingerprints(tmp_path):
    want = json.loads(GOLDEN.read_text())
    got = build(tmp_path)
    assert len(got) > 10
    diff = first_difference(got, want)
    assert diff is None, f"fingerprint drift at {diff} (see the docstring to regenerate after a deliberate change)"


def test_first_difference_names_episode_and_table():
    a = {"e1": {"fingerprint": "x", "tables": {"frames": "1", "map": "2"}}}
    b = {"e1": {"fingerprint": "y", "tables": {"frames": "1", "map": "3"}}}
    assert first_difference(a, b) == "episode e1, table map"
    assert first_difference(a, a) is None


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_golden_fingerprints.py --write")
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        GOLDEN.write_text(json.dumps(build(Path(d)), indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
