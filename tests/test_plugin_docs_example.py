"""The plugin example of docs/plugins.md loads from a file and evaluates as written."""

from __future__ import annotations

import re
from pathlib import Path

from test_eval_world import world_ds  # noqa: F401  (fixture)

DOC = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def test_docs_example_runs(world_ds, tmp_path):
    plugin, run = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)[:2]
    f = tmp_path / "hold_speed.py"
    f.write_text(plugin)
    run = (run.replace('"DS"', repr(str(world_ds))).replace("hold_speed.py", str(f))
           .replace('"runs/hold"', repr(str(tmp_path / "out"))))
    scope: dict = {}
    exec(run, scope)  # the library example as written, on the test world
    s = scope["summary"]
    assert s["episodes"] == 3 and s["plugin_faults"]["episodes"] == 0
    assert s["model"]["name"] == "hold-speed" and s["model"]["kwargs"] == {"speed_mps": 7.0}
