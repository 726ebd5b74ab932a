"""Named subset presets: a selection plus a split recipe.

``md-nex-outdoor`` is the full MD-NEX Outdoor-Driving benchmark: BDD-X clips, nuScenes and Waymo
episodes, split by log (a BDD-X video is a log: its rows never span two splits) in the benchmark's
proportions, stratified by source. ``md-nex-outdoor-nw`` is built from it by leaving BDD-X out, with
the same split recipe, so its episodes (and dataset fingerprint) are those it always had. (A test
floor counts each build's own test split, so with one the two builds' nuScenes / Waymo tests differ.)

``md-nex-outdoor-nw`` is the MD-NEX Outdoor-Driving subset the XYZ-Drive evaluation uses:
nuScenes and Waymo episodes only (BDD-X clips are excluded because they lack the full set
of modalities), split by log in the benchmark's proportions 10,200 / 1,546 / 600
(train / val / test, 12,346 episodes). Episodes tagged ``implausible_motion`` (an ego pose
jump, see ``converters/plausibility.py``) are left out before the split, so the test split never
judges a teleporting log replay and no label derived from a jump is trained on; the manifest and
the data card count them. ``min_test_episodes`` is an explicit, recorded deviation for small
datasets: whole logs move from train to test until the floor is met.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from mdnex.constants import IMPLAUSIBLE_MOTION_TAG
from mdnex.errors import MdnexError
from mdnex.subset.select import Selection
from mdnex.subset.split import SplitSpec

MDNEX_OUTDOOR_COUNTS = (("train", 10_200.0), ("val", 1_546.0), ("test", 600.0))
"""Episode counts of the MD-NEX Outdoor-Driving split (used as ratios)."""
REPORTED_COUNTS: dict[str, tuple[tuple[str, int], ...]] = {
    "md-nex-outdoor": tuple((k, int(v)) for k, v in MDNEX_OUTDOOR_COUNTS),
    "md-nex-outdoor-nw": tuple((k, int(v)) for k, v in MDNEX_OUTDOOR_COUNTS),
}
"""Per preset, the split sizes the paper reports (episodes, all sources together): shown on the data card
as *reported* beside what a build holds. The paper gives no per-source breakdown."""


@dataclass(frozen=True)
class Preset:
    """A named recipe: what to select and how to split it."""

    name: str
    description: str
    sources: tuple[str, ...]
    exclude_sources: tuple[str, ...]
    ratios: tuple[tuple[str, float], ...]
    exclude_tags: tuple[str, ...] = ()
    by: str = "log"
    stratify: str | None = "source"

    def selection(self, where: str | None = None, limit: int | None = None, fraction: float | None = None,
                  seed: int = 0) -> Selection:
        return Selection(where=where, sources=self.sources, exclude_sources=self.exclude_sources,
                         exclude_tags=self.exclude_tags, limit=limit, fraction=fraction, seed=seed)

    def split(self, seed: int = 0, min_test_episodes: int = 0) -> SplitSpec:
        return SplitSpec(ratios=self.ratios, seed=seed, by=self.by, stratify=self.stratify,
                         min_test_episodes=min_test_episodes)


MD_NEX_OUTDOOR = Preset(
    name="md-nex-outdoor",
    description="MD-NEX Outdoor-Driving, BDD-X clips + nuScenes + Waymo segments (no implausible_motion), "
                "split by log 10,200 / 1,546 / 600",
    sources=("bddx", "nuscenes", "waymo"),
    exclude_sources=(),
    ratios=MDNEX_OUTDOOR_COUNTS,
    exclude_tags=(IMPLAUSIBLE_MOTION_TAG,),
)

MD_NEX_OUTDOOR_NW = replace(
    MD_NEX_OUTDOOR,
    name="md-nex-outdoor-nw",
    description="MD-NEX Outdoor-Driving, nuScenes + Waymo segments (no BDD-X, no implausible_motion), "
                "split by log 10,200 / 1,546 / 600",
    sources=tuple(s for s in MD_NEX_OUTDOOR.sources if s != "bddx"),
    exclude_sources=("bddx",),
)
"""The paper's subset: the full preset without BDD-X, same split recipe."""

PRESETS: dict[str, Preset] = {p.name: p for p in (MD_NEX_OUTDOOR, MD_NEX_OUTDOOR_NW)}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise MdnexError("--preset", f"unknown preset {name!r} (known: {', '.join(sorted(PRESETS))})") from None


def build_preset(inputs, out, name: str = "md-nex-outdoor-nw", seed: int = 0, min_test_episodes: int = 0,
                 mode: str = "link", where: str | None = None, overwrite: bool = False,
                 reuse: bool = False, command: str | None = None) -> dict:
    """Build preset ``name`` from ``inputs`` into ``out``. Returns the manifest.

    ``reuse=True`` keeps an ``out`` already built by the same recipe from the same inputs.
    """
    from mdnex.subset.build import make_subset  # here: build -> card -> presets imports this module

    p = get_preset(name)
    cmd = command or (f"mdnex subset --preset {name} --seed {seed}"
                      + (f" --min-test-episodes {min_test_episodes}" if min_test_episodes else ""))
    return make_subset(inputs, out, p.selection(where=where, seed=seed), p.split(seed, min_test_episodes),
                       mode=mode, command=cmd, preset=name, overwrite=overwrite, reuse=reuse)
