"""docs/architecture.md's graph table is the wiring's own description: it cannot drift."""

from __future__ import annotations

from pathlib import Path

from capsule_actors.wiring import graph_table, wired_graph_description

DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"
BEGIN = "tests/test_docs_graph.py fails when it differs from the wiring -->\n"
END = "<!-- end of graph table -->"


def _doc_table(text: str) -> str:
    start = text.index(BEGIN) + len(BEGIN)
    return text[start:text.index(END, start)]


def test_the_documented_graph_is_the_wired_graph() -> None:
    expected = graph_table(wired_graph_description())
    assert _doc_table(DOC.read_text(encoding="utf-8")) == expected, \
        "regenerate the table with `python -m capsule_actors.wiring`"


def test_a_changed_wiring_changes_the_table() -> None:
    d = wired_graph_description()
    before = graph_table(d)
    d["actors"]["tracker"]["inputs"]["sensor_config"] = "drop_oldest"
    assert graph_table(d) != before
    d["actors"]["tracker"]["capacity"] = 9
    assert "| tracker | 9 |" in graph_table(d)
