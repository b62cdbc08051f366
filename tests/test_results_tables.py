"""The README's number tables are what the committed JSON gives (tools/results_tables.py), never typed by hand."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("results_tables", ROOT / "tools" / "results_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_generated_table_matches_its_json():
    tool = _tool()
    text = (ROOT / "README.md").read_text()
    names = tool.present(text)
    assert names and len(names) == len(set(names)) and set(names) <= set(tool.TABLES), names  # each at most once
    _, changed = tool.render(text)
    assert changed == [], f"stale README tables {changed}: run python tools/results_tables.py"


def test_a_hand_edit_is_caught():
    tool = _tool()
    text = (ROOT / "README.md").read_text()
    start = text.index("<!-- table:convergence -->\n") + len("<!-- table:convergence -->\n")
    edited = text[:start] + "| a number typed by hand | 0.1 |\n" + text[start:]
    _, changed = tool.render(edited)
    assert changed == ["convergence"]
