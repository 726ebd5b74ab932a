"""``mdnex convert``: the group of source converters (nuscenes, waymo, scenarionet)."""

from mdnex.cli import main


@main.group("convert")
def convert() -> None:
    """Convert raw nuScenes / Waymo / ScenarioNet data into an MD-NEX dataset."""
