"""Plugin API: loading by name, module:Class and file.py:Class; validation; identity."""

from __future__ import annotations

import textwrap

import pytest
from click.testing import CliRunner

from mdnex.cli import main
from mdnex.errors import MdnexError
from mdnex.plugin import BUILTIN_MODELS, installed_models, load_model, resolve_model_class

GOOD = textwrap.dedent('''
    import numpy as np
    from mdnex.sim.observation import Actions

    class Straight:
        name = "straight"
        description = "Drives straight at a fixed speed."
        inputs = frozenset({"ego"})

        def __init__(self, speed_norm=0.2):
            self.speed_norm = speed_norm

        def reset(self, episodes):
            pass

        def act(self, obs):
            n = len(obs)
            return Actions(np.zeros(n), np.full(n, self.speed_norm))
''')


BASELINES = {n: t for n, t in BUILTIN_MODELS.items() if t.startswith("mdnex.models.baselines.")}


def test_builtin_names_resolve():
    assert len(BASELINES) == 6
    for name, target in BASELINES.items():
        cls = resolve_model_class(name)
        assert cls.name == name and f"{cls.__module__}:{cls.__qualname__}" == target
        assert "\n" not in cls.description.strip()
    assert set(BUILTIN_MODELS) <= set(installed_models())


def test_bundled_models_have_one_registry():
    """BUILTIN_MODELS is the only list of bundled models: pyproject.toml declares no mdnex.models entry
    points of its own, and a bundled name resolves to its BUILTIN_MODELS class whatever is installed."""
    import tomllib
    from importlib.metadata import EntryPoint
    from pathlib import Path
    from unittest import mock

    from mdnex.plugin import ENTRY_POINT_GROUP

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    assert ENTRY_POINT_GROUP not in project.get("entry-points", {})
    stale = {"expert": EntryPoint("expert", "mdnex.models.baselines.random_model:RandomModel", ENTRY_POINT_GROUP)}
    with mock.patch("mdnex.plugin._entry_points", return_value=stale):
        assert resolve_model_class("expert").name == "expert"
        assert installed_models()["expert"] == BUILTIN_MODELS["expert"]


def test_module_and_file_specs(tmp_path):
    cls = resolve_model_class("mdnex.models.baselines.pure_pursuit:PurePursuitModel")
    assert cls.name == "pure-pursuit"
    f = tmp_path / "my_model.py"
    f.write_text(GOOD)
    m = load_model(f"{f}:Straight", speed_norm=0.3)
    assert m.name == "straight" and m.plugin.speed_norm == 0.3 and m.inputs == frozenset({"ego"})
    ident = m.identity()
    assert ident["class"].endswith(":Straight") and len(ident["config_hash"]) == 64
    # the hash follows the configuration
    assert load_model(f"{f}:Straight", speed_norm=0.3).config_hash() == m.config_hash()
    assert load_model(f"{f}:Straight", speed_norm=0.4).config_hash() != m.config_hash()


@pytest.mark.parametrize("body, message", [
    ("class M:\n    name = 'm'\n    inputs = frozenset()\n    def reset(self, e): pass\n    def act(self, o): pass\n",
     "description"),
    ("class M:\n    name = 'm'\n    description = 'x'\n    inputs = frozenset({'lidar'})\n"
     "    def reset(self, e): pass\n    def act(self, o): pass\n", "inputs"),
    ("class M:\n    name = 'm'\n    description = 'x'\n    inputs = frozenset()\n    def reset(self, e): pass\n",
     "act"),
    ("raise RuntimeError('boom at import')\nclass M: pass\n", "boom at import"),
])
def test_bad_plugins_are_one_line_errors(tmp_path, body, message):
    f = tmp_path / "bad.py"
    f.write_text(body)
    with pytest.raises(MdnexError) as e:
        load_model(f"{f}:M")
    assert message in str(e.value) and "\n" not in str(e.value)


def test_unknown_model_and_missing_class(tmp_path):
    with pytest.raises(MdnexError, match="unknown model"):
        load_model("no-such-model")
    f = tmp_path / "m.py"
    f.write_text(GOOD)
    with pytest.raises(MdnexError, match="no attribute"):
        load_model(f"{f}:Nope")
    with pytest.raises(MdnexError, match="not found"):
        load_model(f"{tmp_path / 'absent.py'}:M")
    with pytest.raises(MdnexError, match="no checkpoint"):
        load_model("pure-pursuit", checkpoint=str(f))


def test_constructor_crash_is_contained(tmp_path):
    f = tmp_path / "m.py"
    f.write_text(GOOD)
    with pytest.raises(MdnexError, match="building the model failed"):
        load_model(f"{f}:Straight", no_such_kwarg=1)


def test_models_command_lists_descriptions():
    r = CliRunner().invoke(main, ["models"])
    assert r.exit_code == 0, r.output
    lines = {ln.split()[0]: ln for ln in r.output.splitlines() if ln.strip()}
    for name in BASELINES:
        assert name in lines and resolve_model_class(name).description in lines[name]
    r = CliRunner().invoke(main, ["models", "--info", "pure-pursuit", "--json"])
    assert r.exit_code == 0 and '"pure-pursuit"' in r.output
    r = CliRunner().invoke(main, ["models", "--info", "nope"])
    assert r.exit_code != 0 and "unknown model" in r.output


def test_the_public_api_and_the_abstract_contract():
    import mdnex
    from mdnex import Actions, DrivingModel, EpisodeInfo, ModelPlugin, Observations, evaluate, load_model
    from mdnex.api import ModelPlugin as ApiPlugin

    assert ModelPlugin is ApiPlugin and callable(evaluate) and callable(mdnex.open_dataset)
    assert EpisodeInfo.__module__ == "mdnex.api" and Observations.__name__ == "Observations" and Actions

    class NoAct(ModelPlugin):
        name, description = "no-act", "forgets act"

        def reset(self, episodes):
            pass

    with pytest.raises(TypeError, match="abstract"):
        NoAct()
    for name in ("expert", "pure-pursuit", "pdm-planner"):
        assert isinstance(load_model(name).plugin, DrivingModel), name
    with pytest.raises(AttributeError):
        _ = mdnex.no_such_thing
