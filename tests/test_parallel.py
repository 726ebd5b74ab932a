"""The shared executor gives identical results in-process, in a process pool and on Ray."""

from __future__ import annotations

import pytest

from mdnex.errors import MdnexError
from mdnex.parallel import run_items


def square_or_fail(x: int) -> int:
    if x == 3:
        raise ValueError("item 3 is broken")
    return x * x


def _collect(**kw):
    return {item: (r if not isinstance(r, Exception) else str(r))
            for item, r in run_items(square_or_fail, range(6), **kw)}


def test_local_pool_equals_in_process():
    one = _collect(workers=1)
    assert one == {0: 0, 1: 1, 2: 4, 3: "item 3 is broken", 4: 16, 5: 25}
    assert _collect(workers=2) == one


def test_ray_equals_local(ray_module):
    assert _collect(workers=2, executor="ray") == _collect(workers=1)


def test_bad_executor():
    with pytest.raises(MdnexError):
        list(run_items(square_or_fail, [1], executor="slurm"))
