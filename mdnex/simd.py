"""numpy's SIMD level, held below AVX-512 so that converted datasets are bit-identical on any CPU.

numpy picks its float64 ``sin``/``cos``/``exp``/``log`` kernels at import time from the CPU's
features. Its AVX-512 kernels round differently from the AVX2 and baseline ones (by an ulp), so
the same conversion gives other table bytes, and so another dataset fingerprint, on an AVX-512
machine. Holding the dispatch below AVX-512 makes the fingerprints of the default world and of
converted real data the same on every x86-64 machine. numpy reads ``NPY_DISABLE_CPU_FEATURES``
once, when it is first imported: :func:`pin_numpy_simd` runs when ``mdnex`` is imported, so it
holds for the ``mdnex`` command line and its worker processes, and for library users who import
``mdnex`` before numpy. A value the user set is kept.
"""

from __future__ import annotations

import os
import sys

NUMPY_DISABLED_FEATURES = "X86_V4 AVX512_ICL AVX512_SPR"
"""numpy's dispatch groups above x86-64-v3 (AVX-512), for ``NPY_DISABLE_CPU_FEATURES``."""

ENV_VAR = "NPY_DISABLE_CPU_FEATURES"


def pin_numpy_simd() -> bool:
    """Set ``NPY_DISABLE_CPU_FEATURES`` unless numpy is loaded or the user set it; True if it applies."""
    if "numpy" in sys.modules or ENV_VAR in os.environ:
        return False
    os.environ[ENV_VAR] = NUMPY_DISABLED_FEATURES
    return True
