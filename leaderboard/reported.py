"""Registry of published ("reported") results, one YAML file per source table.

Reported rows are never mixed into measured cells: every consumer labels them
``reported`` and shows the citation. Fractions throughout (SR 0.95, not 95).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import yaml

from mdnex.errors import MdnexError

REPORTED_DIR = Path(__file__).resolve().parent / "reported"
TABLES = ("sota", "ablations")


@dataclass(frozen=True)
class Citation:
    title: str
    authors: str
    arxiv: str
    url: str

    def __post_init__(self) -> None:
        if not (self.title and self.arxiv and self.url.startswith("http")):
            raise ValueError("Citation needs a title, an arXiv id and a URL")

    def short(self) -> str:
        return f"arXiv {self.arxiv}"


@dataclass(frozen=True)
class ReportedResult:
    """One published row. ``delta_sr_pp``: SR change vs the full model [percentage points]."""

    table: str
    id: str
    model: str
    sr: float
    spl: float
    collision_rate: float | None
    citation: Citation
    measured_by: str
    change: str = ""
    delta_sr_pp: float | None = None
    original: Citation | None = None

    def __post_init__(self) -> None:
        if self.table not in TABLES:
            raise ValueError(f"unknown reported table {self.table!r}")
        for name in ("sr", "spl", "collision_rate"):
            v = getattr(self, name)
            if v is None and name == "collision_rate":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{self.id}: {name} must be a fraction in [0, 1], got {v!r}")

    @property
    def label(self) -> str:
        return f"{self.model} (reported, {self.citation.short()})"


def _citation(d, where) -> Citation:
    if not isinstance(d, dict):
        raise MdnexError(where, "citation must be a mapping")
    try:
        return Citation(str(d["title"]), str(d.get("authors", "")), str(d["arxiv"]), str(d["url"]))
    except (KeyError, ValueError) as e:
        raise MdnexError(where, f"bad citation: {e}") from e


def load_file(path: Path) -> list[ReportedResult]:
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise MdnexError(path, f"unreadable registry file: {e}") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("entries"), list):
        raise MdnexError(path, "expected a mapping with an 'entries' list")
    table = doc.get("table")
    out = []
    for i, e in enumerate(doc["entries"]):
        where = f"{path}#entries[{i}]"
        if not isinstance(e, dict):
            raise MdnexError(where, "entry must be a mapping")
        cit = e.get("citation", doc.get("citation"))
        if cit is None:
            raise MdnexError(where, "every reported entry needs a citation")
        try:
            d = e.get("delta_sr")
            out.append(ReportedResult(
                table=str(table), id=str(e["id"]), model=str(e["model"]), sr=e["sr"], spl=e["spl"],
                collision_rate=e.get("collision_rate"), citation=_citation(cit, where),
                measured_by=str(e.get("measured_by", doc.get("measured_by", ""))),
                change=str(e.get("change", "")), delta_sr_pp=None if d is None else float(d),
                original=_citation(e["original"], where) if "original" in e else None))
        except (KeyError, ValueError, TypeError) as err:
            raise MdnexError(where, f"bad entry: {err}") from err
    return out


@lru_cache(maxsize=4)
def _load_dir(folder: str) -> tuple[ReportedResult, ...]:
    rows: list[ReportedResult] = []
    for p in sorted(Path(folder).glob("*.yaml")):
        rows += load_file(p)
    ids = [(r.table, r.id) for r in rows]
    if len(set(ids)) != len(ids):
        raise MdnexError(folder, "duplicate reported ids")
    return tuple(rows)


def load_reported(table: str | None = None, folder: Path = REPORTED_DIR) -> list[ReportedResult]:
    """All registry rows, or those of one table (``sota`` | ``ablations``)."""
    rows = _load_dir(str(folder))
    return [r for r in rows if table is None or r.table == table]


def reported_by_id(table: str, rid: str) -> ReportedResult | None:
    for r in load_reported(table):
        if r.id.lower() == rid.lower():
            return r
    return None
