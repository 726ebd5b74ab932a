"""numpy's SIMD level is held below AVX-512 when ``mdnex`` loads first (mdnex.simd)."""

from __future__ import annotations

import os
import subprocess
import sys

from mdnex.simd import ENV_VAR, NUMPY_DISABLED_FEATURES


def _env_after(code: str, **env: str) -> str:
    base = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    proc = subprocess.run([sys.executable, "-c", code + f"; import os; print(os.environ.get({ENV_VAR!r}, '-'))"],
                          env={**base, **env}, capture_output=True, text=True, timeout=120, check=True)
    return proc.stdout.strip().splitlines()[-1]


def test_importing_mdnex_first_pins_numpy_below_avx512():
    assert _env_after("import mdnex, numpy") == NUMPY_DISABLED_FEATURES


def test_numpy_loaded_first_or_a_users_choice_is_left_alone():
    assert _env_after("import numpy, mdnex") == "-"
    assert _env_after("import mdnex", **{ENV_VAR: "AVX2"}) == "AVX2"


def test_the_command_line_runs_pinned():
    code = "import sys; sys.argv = ['mdnex', '--version']; from mdnex.cli import main; import numpy"
    assert _env_after(code) == NUMPY_DISABLED_FEATURES
