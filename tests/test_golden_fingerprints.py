"""Golden fingerprints: a small synth world, converted, must give the recorded bytes on any machine.

Two scenes per product (nuScenes scenes, Waymo Perception segments, WOMD scenarios), camera
images included, cut into the main job's 8 s windows. Every episode fingerprint and every
table digest is compared with ``tests/golden/synth_fingerprints.json``; a mismatch names the
first differing episode and table. The recorded values come from the locked environment
(``requirements.lock``) with numpy held below AVX-512 (:mod:`mdnex.simd`: its AVX-512 float64
kernels round differently), as the ``mdnex`` command line holds it. pytest has loaded numpy
before the test runs, so the world is built in a fresh interpreter that imports ``mdnex`` first.
Regenerate them, after a deliberate change of the converters, the synth world or the
locked versions, with::

    python tests/test_golden_fingerprints.py --write
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import mdnex
from mdnex.io.fingerprint import table_digest
from mdnex.paths import EPISODE_TABLES
from mdnex.simd import ENV_VAR

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "synth_fingerprints.json"
SCENES = 2


def build_in_fresh_interpreter(tmp: Path) -> dict:
    """:func:`build` in a fresh interpreter, numpy's SIMD level held as :mod:`mdnex.simd` holds it."""
    out = tmp / "fingerprints.json"
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    proc = subprocess.run([sys.executable, __file__, "--dump", str(tmp), str(out)], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(out.read_text())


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
    got = build_in_fresh_interpreter(tmp_path)
    assert len(got) > 10
    diff = first_difference(got, want)
    assert diff is None, f"fingerprint drift at {diff} (see the docstring to regenerate after a deliberate change)"


def test_first_difference_names_episode_and_table():
    a = {"e1": {"fingerprint": "x", "tables": {"frames": "1", "map": "2"}}}
    b = {"e1": {"fingerprint": "y", "tables": {"frames": "1", "map": "3"}}}
    assert first_difference(a, b) == "episode e1, table map"
    assert first_difference(a, a) is None


if __name__ == "__main__":
    import tempfile

    if sys.argv[1:2] == ["--dump"] and len(sys.argv) == 4:
        Path(sys.argv[3]).write_text(json.dumps(build(Path(sys.argv[2]))))
    elif sys.argv[1:] == ["--write"]:
        with tempfile.TemporaryDirectory() as d:
            GOLDEN.write_text(json.dumps(build_in_fresh_interpreter(Path(d)), indent=1, sort_keys=True) + "\n")
        print(f"wrote {GOLDEN}")
    else:
        sys.exit("usage: python tests/test_golden_fingerprints.py --write")
