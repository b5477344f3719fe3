"""The "Where simdex stands" table: generated from the sections, kept current by every write."""

from __future__ import annotations

from simdex.bench import DOC, write_section
from simdex.bench.standing import headlines, with_standing

POOL = """## Pool

| measure | value | target | met |
|---|---|---|---|
| build throughput | 29,113 frames/s |  |  |
| gather | 738,525 windows/s | ≥ 500,000 windows/s | yes |
"""
MINED = """## Mined

- Hubs: no sample serves more than 5.0% of the anchors (target 10 %: met); before, 94%.
- offset: aligned p@10 is at worst 0.76, 1.00 of clean: target ≥ 0.9 × clean met.
"""


def test_every_figure_with_a_target_gets_a_row_with_its_section_date(tmp_path):
    doc = tmp_path / "bench.md"
    when = 1_766_000_000.0  # 2025-12-17
    write_section("pool", POOL, command="simdex bench pool", doc=doc, when=when)
    write_section("mined", MINED, command="simdex bench mined", doc=doc)
    text = doc.read_text()
    rows = headlines(text)
    assert [(r["section"], r["target"], r["met"]) for r in rows] == [
        ("pool", "≥ 500,000 windows/s", "yes"), ("mined", "10 %", "met"),
        ("mined", "≥ 0.9 × clean", "met")]
    assert rows[0]["figure"] == "gather: 738,525 windows/s" and rows[0]["date"] == "2025-12-17"
    # the block opens the document, before the first section, and follows a rewrite
    assert text.index("## Where simdex stands") < text.index("<!-- bench:pool -->")
    write_section("pool", POOL.replace("738,525", "612,000"), command="x", doc=doc, when=when)
    again = doc.read_text()
    assert "gather: 612,000 windows/s" in again and "738,525" not in again
    assert again.count("<!-- bench:standing -->") == 1
    assert with_standing(again) == again  # generated, so a second pass changes nothing


def test_the_repository_document_is_current_and_its_notes_are_linked():
    text = DOC.read_text()
    assert with_standing(text) == text, "run: simdex bench standing"
    notes = DOC.parent / "notes"
    for path in sorted(notes.glob("*.md")):
        assert f"(notes/{path.name})" in text, path
        assert path.read_text().strip()
