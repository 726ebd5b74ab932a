"""The model registry and loader: find a plugin class by name and build it with its identity.

The contract a model implements (:class:`~mdnex.api.DrivingModel`, :class:`~mdnex.api.ModelPlugin`,
:class:`~mdnex.api.EpisodeInfo`) lives in :mod:`mdnex.api` and is re-exported here. A model is a
class with class attributes ``name``, ``description`` (one line) and ``inputs`` (a subset of
:data:`mdnex.sim.observation.INPUTS`; the loader reads only those), a batched
``reset(episodes: list[EpisodeInfo])`` and a batched ``act(observations: Observations) -> Actions``.
Subclassing :class:`ModelPlugin` is optional; any class with these members loads. See
``docs/plugins.md``.

Models are found by name (the bundled ones in :data:`BUILTIN_MODELS`, third-party ones in the
``mdnex.models`` entry-point group), by ``module:Class`` or by ``path/to/file.py:Class``.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import importlib.util
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mdnex.api import (  # noqa: F401 - re-exported
    DrivingModel,
    EpisodeInfo,
    ExpertLabels,
    ModelPlugin,
    default_config_hash,
)
from mdnex.errors import MdnexError
from mdnex.sim.observation import INPUTS, Actions, Observations  # noqa: F401 - the contract's types, re-exported

ENTRY_POINT_GROUP = "mdnex.models"

BUILTIN_MODELS: dict[str, str] = {
    "expert": "mdnex.models.baselines.expert:ExpertModel",
    "constant-velocity": "mdnex.models.baselines.constant_velocity:ConstantVelocityModel",
    "pure-pursuit": "mdnex.models.baselines.pure_pursuit:PurePursuitModel",
    "physnav-dg": "mdnex.models.baselines.physnav_dg:PhysNavDGModel",
    "pdm-planner": "mdnex.models.baselines.pdm_planner:PDMPlannerModel",
    "random": "mdnex.models.baselines.random_model:RandomModel",
    "xyz-drive": "mdnex.models.xyz_drive.plugin:XYZDrivePlugin",
}
"""The bundled models, in the order ``mdnex reproduce`` evaluates them: the one registry of them.
mdnex declares no ``mdnex.models`` entry points of its own and a bundled name always resolves here,
so installed (possibly stale) metadata never points one elsewhere; the entry-point group is how
third-party packages add models."""


# --- loading -------------------------------------------------------------------------------


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _import_target(target: str, where: str) -> type:
    module_part, _, attr = target.rpartition(":")
    if not module_part or not attr:
        raise MdnexError(where, f"expected module:Class or path/file.py:Class, got {target!r}")
    try:
        if module_part.endswith(".py") or "/" in module_part or "\\" in module_part:
            path = Path(module_part).expanduser().resolve()
            if not path.is_file():
                raise MdnexError(path, "model file not found")
            mod_name = "mdnex_plugin_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
            module = sys.modules.get(mod_name)
            if module is None:
                spec = importlib.util.spec_from_file_location(mod_name, path)
                if spec is None or spec.loader is None:
                    raise MdnexError(path, "cannot import this file as a Python module")
                module = importlib.util.module_from_spec(spec)
                sys.modules[mod_name] = module  # lets dataclasses/pickling resolve the module
                try:
                    spec.loader.exec_module(module)
                except BaseException:
                    sys.modules.pop(mod_name, None)
                    raise
        else:
            module = importlib.import_module(module_part)
    except MdnexError:
        raise
    except Exception as e:  # a plugin's import-time crash is the plugin's fault, one line
        raise MdnexError(where, f"importing {module_part} failed: {type(e).__name__}: {e}") from e
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise MdnexError(where, f"{module_part} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not isinstance(obj, type):
        raise MdnexError(where, f"{target} is not a class")
    return obj


def resolve_model_class(spec: str) -> type[DrivingModel]:
    """The plugin class for a name (bundled or entry point), ``module:Class`` or ``file.py:Class``."""
    spec = spec.strip()
    if spec in BUILTIN_MODELS:
        cls = _import_target(BUILTIN_MODELS[spec], spec)
    elif ":" in spec and spec not in _entry_points():
        cls = _import_target(spec, spec)
    else:
        eps = _entry_points()
        if spec in eps:
            try:
                cls = eps[spec].load()
            except Exception as e:
                raise MdnexError(spec, f"loading entry point {eps[spec].value} failed: "
                                       f"{type(e).__name__}: {e}") from e
        else:
            known = ", ".join(sorted(set(eps) | set(BUILTIN_MODELS)))
            raise MdnexError(spec, f"unknown model (installed: {known}; or give module:Class or file.py:Class)")
    check_plugin_class(cls, spec)
    return cls


def check_plugin_class(cls: type, where: str) -> None:
    """Raise MdnexError unless ``cls`` has the members the plugin API requires."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise MdnexError(where, "plugin class needs a non-empty str attribute 'name'")
    desc = getattr(cls, "description", None)
    if not isinstance(desc, str) or not desc.strip() or "\n" in desc.strip():
        raise MdnexError(where, "plugin class needs a one-line str attribute 'description'")
    inputs = getattr(cls, "inputs", None)
    if not isinstance(inputs, (set, frozenset, tuple, list)) or not set(inputs) <= INPUTS:
        raise MdnexError(where, f"plugin 'inputs' must be a subset of {sorted(INPUTS)}, got {inputs!r}")
    for meth in ("reset", "act"):
        if not callable(getattr(cls, meth, None)):
            raise MdnexError(where, f"plugin class has no method {meth}()")


@dataclass(frozen=True)
class ModelSpec:
    """How to build a model in any process: picklable, so work items can carry it."""

    model: str
    checkpoint: str | None = None
    kwargs: tuple[tuple[str, Any], ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not self.model:
            raise ValueError("ModelSpec.model is empty")

    @classmethod
    def of(cls, model: str, checkpoint: str | Path | None = None, kwargs: dict | None = None) -> ModelSpec:
        """The spec of ``model`` with constructor ``kwargs`` (stored sorted: equal kwargs, equal specs)."""
        return cls(model, None if checkpoint is None else str(checkpoint), tuple(sorted((kwargs or {}).items())))

    def build(self) -> LoadedModel:
        return load_model(self.model, self.checkpoint, **dict(self.kwargs))


@dataclass
class LoadedModel:
    """A constructed plugin plus its identity (what results record)."""

    plugin: Any
    cls: type[DrivingModel]
    spec: str
    checkpoint: str | None
    kwargs: dict

    @property
    def name(self) -> str:
        return self.cls.name

    @property
    def inputs(self) -> frozenset[str]:
        return frozenset(self.cls.inputs)

    @property
    def privileged(self) -> bool:
        return bool(getattr(self.cls, "privileged", False))

    def config_hash(self) -> str:
        fn = getattr(self.plugin, "config_hash", None)
        if callable(fn):
            try:
                value = fn()
                if isinstance(value, str) and value:
                    return value
            except Exception as e:
                raise MdnexError(self.name, f"config_hash() failed: {type(e).__name__}: {e}") from e
        return default_config_hash(self.cls, self.kwargs, self.checkpoint)

    def parameter_count(self) -> int | None:
        """``plugin.parameter_count()`` when defined, else the size of a torch ``plugin.model``, else None."""
        fn = getattr(self.plugin, "parameter_count", None)
        try:
            if callable(fn):
                n = fn()
                return int(n) if n is not None else None
            model = getattr(self.plugin, "model", None)
            if model is not None and callable(getattr(model, "parameters", None)) and "torch" in sys.modules:
                return int(sum(p.numel() for p in model.parameters()))
        except Exception as e:
            raise MdnexError(self.name, f"counting parameters failed: {type(e).__name__}: {e}") from e
        return None

    def training_lineage(self) -> dict | None:
        """``plugin.training_lineage()`` when the plugin defines it (what a checkpoint was trained on), else None."""
        fn = getattr(self.plugin, "training_lineage", None)
        if not callable(fn):
            return None
        try:
            value = fn()
        except Exception as e:
            raise MdnexError(self.name, f"training_lineage() failed: {type(e).__name__}: {e}") from e
        return dict(value) if value else None

    def identity(self) -> dict:
        """The ``model`` record of results: id, class, config hash, checkpoint, kwargs, parameters."""
        return {"name": self.name, "spec": self.spec, "parameters": self.parameter_count(),
                "class": f"{self.cls.__module__}:{self.cls.__qualname__}",
                "config_hash": self.config_hash(), "checkpoint": self.checkpoint,
                "kwargs": {k: self.kwargs[k] for k in sorted(self.kwargs)},
                "inputs": sorted(self.inputs), "privileged": self.privileged}


def load_model(spec: str, checkpoint: str | Path | None = None, **kwargs: Any) -> LoadedModel:
    """Build a plugin from ``spec`` (and ``from_checkpoint`` when a checkpoint is given)."""
    cls = resolve_model_class(spec)
    ckpt = str(checkpoint) if checkpoint is not None else None
    try:
        if ckpt is not None:
            from_checkpoint = getattr(cls, "from_checkpoint", None)
            if not callable(from_checkpoint):
                raise MdnexError(spec, "this model takes no checkpoint (no from_checkpoint)")
            if not Path(ckpt).exists():
                raise MdnexError(ckpt, "checkpoint not found")
            plugin = from_checkpoint(ckpt, **kwargs)
        else:
            plugin = cls(**kwargs)
    except MdnexError:
        raise
    except Exception as e:
        raise MdnexError(spec, f"building the model failed: {type(e).__name__}: {e}") from e
    if ckpt is not None and hasattr(plugin, "_checkpoint") and plugin._checkpoint is None:
        plugin._checkpoint = ckpt
    return LoadedModel(plugin=plugin, cls=cls, spec=spec, checkpoint=ckpt, kwargs=dict(kwargs))


def installed_models() -> dict[str, str]:
    """Name -> ``module:Class`` of every model known by name (a bundled name is never shadowed)."""
    out = {name: ep.value for name, ep in _entry_points().items()}
    out.update(BUILTIN_MODELS)
    return dict(sorted(out.items()))
