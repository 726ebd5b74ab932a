"""The plugin example of docs/plugins.md loads from a file and evaluates as written."""

from __future__ import annotations

import re
from pathlib import Path

from mdnex.eval import evaluate
from test_eval_world import world_ds  # noqa: F401  (fixture)

DOC = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def test_docs_example_runs(world_ds, tmp_path):
    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S).group(1)
    f = tmp_path / "hold_speed.py"
    f.write_text(code)
    s = evaluate(world_ds, f"{f}:HoldSpeed", tmp_path / "out", limit=3, quiet=True,
                 model_kwargs={"speed_mps": 7.0})
    assert s["episodes"] == 3 and s["plugin_faults"]["episodes"] == 0
    assert s["model"]["name"] == "hold-speed" and s["model"]["kwargs"] == {"speed_mps": 7.0}
