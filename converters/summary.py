"""What one converter run did (:class:`ConversionSummary`), the same record for every source."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol


class ConversionDetails(Protocol):
    """Source-specific counts beside the common ones (e.g. BDD-X's CSV rows and skipped actions)."""

    def describe(self) -> str:
        """One clause for the summary line."""


@dataclass(frozen=True)
class ConversionSummary:
    """One run of a converter over its input items (nuScenes scenes, Waymo / ScenarioNet files or
    segments, BDD-X clips).

    ``items``: input items found; ``converted`` by this run; ``skipped``: done by an earlier run;
    ``failed``: {item: one-line reason}, they convert again on a rerun; ``episodes_written`` by this
    run; ``manifest``: the dataset's ``mdnex.json`` after the run (None when not finalised).
    """

    source: str
    items: int
    converted: int
    skipped: int
    failed: Mapping[str, str] = field(default_factory=dict)
    episodes_written: int = 0
    manifest: dict | None = None
    details: ConversionDetails | None = None

    def __post_init__(self) -> None:
        for name in ("items", "converted", "skipped", "episodes_written"):
            if getattr(self, name) < 0:
                raise ValueError(f"ConversionSummary.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def dataset_episodes(self) -> int | None:
        """Episodes the whole dataset holds after the run (None without a manifest)."""
        return None if self.manifest is None else int(self.manifest["counts"]["episodes"])

    def line(self) -> str:
        """The one-line account ``mdnex convert`` prints."""
        text = (f"{self.source}: {self.items} items, {self.converted} converted, {self.skipped} already done, "
                f"{len(self.failed)} failed; {self.episodes_written} episodes written")
        if self.details is not None:
            text += f"; {self.details.describe()}"
        if self.dataset_episodes is not None:
            text += f"; dataset has {self.dataset_episodes} episodes"
        return text
