"""docs/format.md documents every field of every table of the format."""

from pathlib import Path

from mdnex.format import schema as S

DOC = (Path(__file__).resolve().parents[1] / "docs" / "format.md").read_text()


def test_every_field_is_documented():
    missing = [f"{t}.{f.name}" for t, sch in [("episodes", S.EPISODES), *S.EPISODE_SCHEMAS.items()]
               for f in sch if f"`{f.name}`" not in DOC]
    assert not missing, missing
