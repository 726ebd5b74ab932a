"""Restricted unpickler: real SD files load; anything that could run code is refused unrun."""

from __future__ import annotations

import os
import pickle
from collections import defaultdict

import numpy as np
import pytest

from mdnex.converters.scenarionet.unpickle import load, loads
from mdnex.errors import MdnexError


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalExploit:
    def __reduce__(self):
        return (eval, ("__import__('os').getcwd()",))


def test_malicious_pickle_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    data = pickle.dumps({"id": "x", "tracks": [_Exploit(marker)]})
    p = tmp_path / "sd_evil.pkl"
    p.write_bytes(data)
    with pytest.raises(MdnexError) as e:
        load(p)
    assert str(p) in str(e.value) and "not allowed" in str(e.value)
    assert ("posix.system" in str(e.value)) or ("os.system" in str(e.value))
    assert not marker.exists()


@pytest.mark.parametrize("obj", [_EvalExploit(), pickle.loads(pickle.dumps(np.random.default_rng(0)))])
def test_other_globals_refused(obj):
    with pytest.raises(MdnexError, match="not allowed"):
        loads(pickle.dumps(obj), "x.pkl")


def test_data_types_admitted():
    dd = defaultdict(int, {"a": 1})
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    obj = loads(pickle.dumps({"dd": dd, "arr": arr, "b": np.bool_(True), "f": np.float64(2.5), "s": {1, 2},
                              "t": (1, "x"), "bytes": b"\x00"}, protocol=4), "x.pkl")
    assert type(obj["dd"]) is dict and obj["dd"] == {"a": 1}
    assert obj["arr"].dtype == np.float32 and np.array_equal(obj["arr"], arr)
    assert obj["f"] == 2.5 and obj["s"] == {1, 2} and obj["t"] == (1, "x")


def test_damaged_pickle_is_one_line(tmp_path):
    data = pickle.dumps({"a": np.zeros(100)})
    with pytest.raises(MdnexError, match="unreadable pickle"):
        loads(data[: len(data) // 2], "cut.pkl")


def test_real_files_load(realdata):
    for p in sorted((realdata / "scenarionet").rglob("*.pkl")):
        sd = load(p)
        assert set(sd) >= {"id", "version", "length", "metadata", "tracks", "dynamic_map_states", "map_features"}
