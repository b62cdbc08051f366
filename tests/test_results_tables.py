"""The number tables of README.md and docs/ are what the committed JSON gives (tools/results_tables.py), never
typed by hand."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("results_tables", ROOT / "tools" / "results_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_page_with_tables_is_covered(tool):
    pages = {p.relative_to(ROOT).as_posix() for p in tool.pages()}
    assert "README.md" in pages and "docs/results.md" in pages, sorted(pages)
    assert {p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").rglob("*.md")} <= pages


def test_every_generated_table_matches_its_json(tool):
    used = set()
    for page in tool.pages():
        where = page.relative_to(ROOT).as_posix()
        text = page.read_text()
        names = tool.present(text)
        assert len(names) == len(set(names)) and set(names) <= set(tool.TABLES), (where, names)  # each at most once
        used |= set(names)
        _, changed = tool.render(text, where)
        assert changed == [], f"stale tables {changed} in {where}: run python tools/results_tables.py"
    assert "claims" in tool.present((ROOT / "README.md").read_text())  # the front page's one result table
    assert used == set(tool.TABLES), f"generated but shown nowhere: {sorted(set(tool.TABLES) - used)}"


def test_check_exits_zero(tool, capsys):
    assert tool.main(["--check"]) == 0, capsys.readouterr().out


def test_a_hand_edit_is_caught(tool):
    for page, name in ((ROOT / "README.md", "claims"), (ROOT / "docs" / "results.md", "dynamics")):
        text = page.read_text()
        start = text.index(f"<!-- table:{name} -->\n") + len(f"<!-- table:{name} -->\n")
        edited = text[:start] + "| a number typed by hand | 0.1 |\n" + text[start:]
        _, changed = tool.render(edited, page.name)
        assert changed == [name], (page, changed)
