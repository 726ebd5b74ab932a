"""Loader of the versioned benchmark rules files (``v1.yaml``, ``v2.yaml`` beside this module; v2 is the default)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import yaml

from mdnex.sim.bicycle import RolloutModel

RULES_DIR = Path(__file__).resolve().parent
DEFAULT_RULES = "v2"


@dataclass(frozen=True)
class Rules:
    """A parsed rules file; ``raw`` keeps every section, ``hash`` the file's sha256."""

    version: str
    hash: str
    rollout: RolloutModel
    raw: dict


@lru_cache(maxsize=8)
def load_rules(name_or_path: str = DEFAULT_RULES) -> Rules:
    path = Path(name_or_path)
    if not path.suffix:
        path = RULES_DIR / f"{name_or_path}.yaml"
    data = path.read_bytes()
    raw = yaml.safe_load(data)
    return Rules(version=str(raw["version"]), hash=hashlib.sha256(data).hexdigest(),
                 rollout=RolloutModel(**raw["rollout"]), raw=raw)
