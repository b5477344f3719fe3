"""The "Where simdex stands" table at the top of ``docs/benchmarks.md``: one row per headline
figure (a figure with a target), generated from what the sections record, never typed.

The sections are the record: each is written by its benchmark from its ``results.json``
(:func:`simdex.bench.write_section`), and the runs' work directories are not kept in the
repository, so the table reads the figures where the sections put them:

- a table of the section whose header has a ``target`` and a ``met`` column (``measure | value |
  target | met``, ``target | measured | met``): each row with a target;
- a line of the section that states ``(target T: met)`` / ``(target T; not met)`` (the reading
  bullets): the figure is the line up to the parenthesis.

Each row carries the section's date (its ``*Date:*`` line). :func:`refresh` rewrites the block
between ``<!-- bench:standing -->`` markers, placed after the document's header; every
:func:`simdex.bench.write_section` calls it, so a rerun of any benchmark updates the table, and
``simdex bench standing`` rewrites it from the document as it is.
"""

from __future__ import annotations

import re
from pathlib import Path

NAME = "standing"
MAX_FIGURE = 110
"""Characters of a figure shown (a longer one is cut at a word, with …)."""

_SECTION = re.compile(r"<!-- bench:(?P<name>[\w-]+) -->\n(?P<body>.*?)<!-- /bench:(?P=name) -->",
                      re.S)
_DATE = re.compile(r"^\*Date:\* (?P<date>\d{4}-\d\d-\d\d)", re.M)
_LINES = (
    # "… (target 10 %: met)", "… (target: loses at most 0.01; not met; …)"
    re.compile(r"^(?:- )?(?P<fig>.+?)\s*\(target:?\s*(?P<target>[^;:()]+?)\s*[:;]\s*"
               r"(?P<met>not met|met)\b", re.M),
    # "- offset: … 1.00 of clean: target ≥ 0.9 × clean met."
    re.compile(r"^- (?P<fig>[^\n]+?):?\s+target (?P<target>[^\n]+?) (?P<met>not met|met)\.\s*$",
               re.M),
)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _short(text: str) -> str:
    text = re.sub(r"\s+", " ", text.replace("`", "")).strip()
    if len(text) <= MAX_FIGURE:
        return text
    return text[:MAX_FIGURE].rsplit(" ", 1)[0] + " …"


def _table_rows(body: str) -> list[tuple[str, str, str]]:
    """(figure, target, met) of the rows with a target, in the section's target tables."""
    out = []
    lines = body.splitlines()
    for i, line in enumerate(lines[:-1]):
        if not line.startswith("|") or not re.match(r"^\|[-| ]+\|$", lines[i + 1].strip()):
            continue
        head = [h.lower() for h in _cells(line)]
        if "target" not in head or "met" not in head:
            continue
        t, m = head.index("target"), head.index("met")
        value = next((head.index(k) for k in ("value", "measured") if k in head), None)
        name = None if head[0] == "target" else 0
        for row in lines[i + 2:]:
            if not row.startswith("|"):
                break
            c = _cells(row)
            if len(c) <= max(t, m) or not c[t]:
                continue
            if name is not None and value is not None and name != value:
                fig = f"{c[name]}: {c[value]}"
            else:
                fig = c[value] if value is not None else c[0]
            out.append((_short(fig), c[t], c[m] or "—"))
    return out


def headlines(text: str) -> list[dict[str, str]]:
    """Every headline figure of the benchmarks document ``text``: section, figure, target,
    met, date (in document order)."""
    rows = []
    for s in _SECTION.finditer(text):
        name, body = s["name"], s["body"]
        if name == NAME:
            continue
        d = _DATE.search(body)
        date = d["date"] if d else "—"
        found = _table_rows(body)
        seen = set()
        for pat in _LINES:
            for m in pat.finditer(body):
                line = body.count("\n", 0, m.start())
                if m["fig"].lstrip().startswith("|") or line in seen:
                    continue
                seen.add(line)
                fig = re.sub(r"\*\*(.+?)\*\*", r"\1", m["fig"].strip())
                found.append((_short(fig), m["target"].strip(), m["met"]))
        rows += [{"section": name, "figure": f, "target": t, "met": mt, "date": date}
                 for f, t, mt in found]
    return rows


def block(text: str) -> str:
    """The generated block (between its markers) for the document ``text``."""
    rows = headlines(text)
    lines = ["<!-- bench:standing -->", "## Where simdex stands", "",
             "Generated from the sections below by `simdex bench standing` (and by every "
             "benchmark's write): each headline figure with its target, whether it is met, and "
             "the date of the run that measured it. The figures and their context are in the "
             "sections.", "",
             "| section | figure | target | met | date |", "|---|---|---|---|---|"]
    for r in rows:
        cells = [r["section"], r["figure"], r["target"], r["met"], r["date"]]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    if not rows:
        lines.append("| — | no section records a target yet | | | |")
    lines.append("<!-- /bench:standing -->")
    return "\n".join(lines)


def with_standing(text: str) -> str:
    """``text`` with its standing block replaced, or inserted before the first section."""
    new = block(text)
    pat = re.compile(r"<!-- bench:standing -->.*?<!-- /bench:standing -->", re.S)
    if pat.search(text):
        return pat.sub(lambda _: new, text)
    first = text.find("<!-- bench:")
    if first < 0:
        return text.rstrip() + "\n\n" + new + "\n"
    return text[:first] + new + "\n\n" + text[first:]


def refresh(doc: Path) -> Path:
    """Rewrite the standing block of the benchmarks document ``doc``."""
    from simdex.io import atomic_write_bytes

    doc = Path(doc)
    text = doc.read_text()
    new = with_standing(text)
    if new != text:
        atomic_write_bytes(doc, new.encode())
    return doc


def register(sub) -> None:
    p = sub.add_parser("standing", help="rewrite the 'Where simdex stands' table of "
                       "docs/benchmarks.md from its sections")
    p.add_argument("--doc", default=None, help="the benchmarks document (default docs/…)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from simdex.bench import DOC

    doc = refresh(Path(args.doc or DOC))
    print(block(doc.read_text()))
    return 0
