"""Packaged templates: the data card and HTML report layouts ship inside the package (read through
``importlib.resources``) and every placeholder of each one is filled in what mdnex writes."""

from __future__ import annotations

import re
import string
from importlib import resources

import pytest
from test_leaderboard_fixtures import make_result
from test_subset_data import make_dataset

from mdnex.leaderboard.report import write_report
from mdnex.leaderboard.results import load_results
from mdnex.subset.card import _empty_card, write_data_card

TEMPLATES = {
    "mdnex.leaderboard": ("page.html", "report.css"),
    "mdnex.subset": ("card.md", "card_empty.md"),
}


def _template(package: str, name: str) -> string.Template:
    return string.Template(resources.files(package).joinpath("templates").joinpath(name).read_text(encoding="utf-8"))


def _left(text: str, template: string.Template) -> list[str]:
    """Placeholders of ``template`` still present in ``text``."""
    return [n for n in template.get_identifiers() if re.search(rf"\$(?:{n}\b|\{{{n}\}})", text)]


@pytest.mark.parametrize("package", sorted(TEMPLATES))
def test_templates_are_found_through_importlib_resources(package):
    folder = resources.files(package).joinpath("templates")
    assert sorted(p.name for p in folder.iterdir()) == sorted(TEMPLATES[package])
    for name in TEMPLATES[package]:
        assert _template(package, name).is_valid(), name


def test_report_pages_fill_every_placeholder(tmp_path):
    paths = write_report(load_results([make_result(tmp_path, "m", [1, 0, 0])]), tmp_path / "rep", title="T $title")
    page = _template("mdnex.leaderboard", "page.html")
    assert page.get_identifiers() == ["title", "css", "body"]
    css = _template("mdnex.leaderboard", "report.css")
    assert css.get_identifiers() == []
    for p in (paths.index, paths.failures):
        text = p.read_text()
        assert _left(text.replace("T $title", ""), page) == [], p.name
        assert f"<style>{css.template.rstrip()}</style>" in text


def test_data_cards_fill_every_placeholder(tmp_path):
    root = make_dataset(tmp_path / "ds", {"nuscenes": 1, "waymo": 1}, windows_per_log=2)
    card = _template("mdnex.subset", "card.md")
    assert len(card.get_identifiers()) > 20
    text = write_data_card(root).read_text()
    assert _left(text, card) == []
    assert "## Label derivation" in text and "$" not in text
    empty = _empty_card("empty", {"format_version": "1", "counts": {"failed_items": 3}})
    assert _left(empty, _template("mdnex.subset", "card_empty.md")) == []
    assert "(3 failed work items; see `ledger/`)" in empty and "$" not in empty
