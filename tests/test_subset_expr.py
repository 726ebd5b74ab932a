"""The --where expression language: parsing, vectorised evaluation, pointed errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mdnex.errors import MdnexError
from mdnex.subset.expr import check, evaluate, parse, tokenize


@pytest.fixture()
def df():
    return pd.DataFrame({
        "episode_id": ["a", "b", "c", "d"],
        "source": ["nuscenes", "waymo", "bddx", "nuscenes"],
        "location": ["boston-seaport", "location_sf", None, "singapore-onenorth"],
        "route_length_m": [10.0, 50.0, np.nan, 31.0],
        "duration_s": [20.0, 20.0, 8.0, 19.9],
        "mean_speed_mps": [2.0, 8.0, 5.0, 6.5],
        "has_camera": [True, True, False, True],
        "has_can": [True, False, False, False],
        "tags": [["rain", "night"], [], None, ["rain"]],
    })


@pytest.mark.parametrize("expr, expected", [
    ("has_camera and route_length > 30", [False, True, False, True]),
    ("has_camera and route_length > 30 and 'rain' in tags", [False, False, False, True]),
    ("'rain' in tags", [True, False, False, True]),
    ("'rain' not in tags", [False, True, True, False]),
    ("not 'rain' in tags", [False, True, True, False]),
    ("source in ['nuscenes', 'waymo']", [True, True, False, True]),
    ("source not in [\"nuscenes\"]", [False, True, True, False]),
    ("'boston' in location", [True, False, False, False]),
    ("location == 'location_sf' or has_can", [True, True, False, False]),
    ("route_length >= 10 and route_length <= 31", [True, False, False, True]),
    ("isnull(route_length)", [False, False, True, False]),
    ("route_length != 10", [False, True, True, True]),   # NaN != 10 is true, like IEEE
    ("route_length / duration > 1.5", [False, True, False, True]),
    ("-mean_speed < -6", [False, True, False, True]),
    ("abs(mean_speed - 5) <= 1.5", [False, False, True, True]),
    ("len(tags) >= 1", [True, False, False, True]),
    ("startswith(location, 'singapore') or endswith(location, '_sf')", [False, True, False, True]),
    ("contains(location, 'seaport')", [True, False, False, False]),
    ("['rain', 'night'] in tags", [True, False, False, False]),
    ("has_camera == true and not (has_can == true)", [False, True, False, True]),
    ("(mean_speed > 1e0) and (duration > .5)", [True, True, True, True]),
    ("true", [True, True, True, True]),
    ("false or 2 > 1", [True, True, True, True]),
])
def test_expressions(df, expr, expected):
    assert evaluate(expr, df).tolist() == expected


def test_aliases_and_unit_names_agree(df):
    assert np.array_equal(evaluate("route_length > 20", df), evaluate("route_length_m > 20", df))
    assert np.array_equal(evaluate("mean_speed > 3", df), evaluate("mean_speed_mps > 3", df))


@pytest.mark.parametrize("expr, pos, words", [
    ("has_camera and route_len > 30", 16, "unknown column 'route_len'"),
    ("route_length > ", 16, "unexpected end"),
    ("source > 3", 8, "cannot compare text"),
    ("1 < route_length < 3", 18, "chained comparison"),
    ("x @ 3", 3, "unexpected character '@'"),
    ("'abc", 1, "unterminated string"),
    ("route_length", 1, "must be a condition"),
    ("(has_camera", 12, "expected ')'"),
    ("__import__('os')", 1, "unknown function '__import__'"),
    ("has_camera.real", 11, "unexpected character '.'"),
    ("tags == 'rain'", 6, "use 'in'"),
    ("has_camera and 3", 16, "expected a condition"),
    ("route_length > 'a'", 14, "cannot compare text"),
    ("abs(1, 2) > 0", 1, "takes 1 argument"),
])
def test_errors_point_at_the_token(df, expr, pos, words):
    with pytest.raises(MdnexError) as ei:
        evaluate(expr, df)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith("--where: ")
    assert words in msg
    assert f"at position {pos}:" in msg
    # the caret sits right before the offending character
    marked = msg.split(f"at position {pos}: ", 1)[1]
    assert marked == expr[:pos - 1] + "^" + expr[pos - 1:]


def test_tokenizer_and_parser_shapes():
    toks = tokenize("a >= 1.5e3 and 'x y' in tags")
    assert [t.kind for t in toks] == ["name", "op", "number", "kw", "string", "kw", "name", "end"]
    tree = parse("a or b and not c")
    assert tree.value == "or" and tree.args[1].value == "and" and tree.args[1].args[1].value == "not"
    flat = parse("a or b or c or d")
    assert flat.kind == "logic" and len(flat.args) == 4


def test_check_without_data():
    check("route_length > 3 and 'rain' in tags", ["route_length_m", "tags"])
    with pytest.raises(MdnexError, match="unknown column 'speed'"):
        check("speed > 3", ["route_length_m"])


def test_vectorised_on_large_table():
    n = 20_000
    rng = np.random.default_rng(0)
    big = pd.DataFrame({"route_length_m": rng.uniform(0, 100, n), "has_camera": rng.random(n) < 0.5,
                        "tags": [["rain"] if i % 3 == 0 else [] for i in range(n)]})
    m = evaluate("has_camera and route_length > 30 and 'rain' in tags", big)
    ref = big["has_camera"] & (big["route_length_m"] > 30) & (np.arange(n) % 3 == 0)
    assert np.array_equal(m, ref.to_numpy())


def test_nullable_flags_and_all_null_columns():
    df = pd.DataFrame({"has_can": pd.Series([True, None, False], dtype=object),
                       "location": pd.Series([None, None, None], dtype=object),
                       "route_length_m": [1.0, None, 3.0]})
    assert evaluate("has_can", df).tolist() == [True, False, False]
    assert evaluate("not has_can", df).tolist() == [False, True, True]
    assert evaluate("location == 'x'", df).tolist() == [False, False, False]
    assert evaluate("route_length > 0", df).tolist() == [True, False, True]


def test_deep_nesting_is_refused_not_a_crash(df):
    for expr in ["(" * 1900 + "true" + ")" * 1900, "not " * 900 + "true", "-" * 3000 + "1 > 0", "[" * 500]:
        with pytest.raises(MdnexError, match="nested deeper than 64"):
            evaluate(expr, df)
    assert evaluate("(" * 20 + "has_can" + ")" * 20, df).tolist() == [True, False, False, False]


def test_internal_columns_are_hidden(df):
    with pytest.raises(MdnexError, match="unknown column '_root'"):
        evaluate("_root == 'x'", df.assign(_root="x"))


def test_long_flat_chains_evaluate(df):
    long_and = "has_camera and " * 260 + "has_camera"
    assert len(long_and) < 4000
    assert evaluate(long_and, df).tolist() == df["has_camera"].tolist()
    assert evaluate("1+" * 1900 + "1 > 1900", df).all()
    assert evaluate("mean_speed - 1 - 1 > 4", df).tolist() == [False, True, False, True]   # left-assoc
    assert evaluate("duration / 2 / 2 == 5", df).tolist() == [True, True, False, False]
