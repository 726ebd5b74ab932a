"""Run one benchmark: ``python -m bench NAME [ARGS...]`` prints a JSON object of figures."""

from __future__ import annotations

import importlib
import inspect
import json
import pkgutil
import platform
import sys
from pathlib import Path


def main() -> int:
    names = sorted(m.name for m in pkgutil.iter_modules([str(Path(__file__).parent)]) if not m.name.startswith("_"))
    if len(sys.argv) < 2 or sys.argv[1] not in names:
        print(f"usage: python -m bench NAME [ARGS...]; NAME is one of {', '.join(names)}", file=sys.stderr)
        return 2
    mod = importlib.import_module(f"bench.{sys.argv[1]}")
    fn = mod.main
    result = fn(sys.argv[2:]) if inspect.signature(fn).parameters else fn()
    if result is not None:
        result = {"benchmark": sys.argv[1], "machine": {"python": platform.python_version(),
                                                        "processor": platform.machine()}, **result}
        print(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
