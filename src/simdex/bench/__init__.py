"""Benchmarks: each measures one claim and writes its section of ``docs/benchmarks.md``.

A benchmark module under ``simdex.bench`` exposes ``register(subparsers)`` (its ``simdex bench
NAME`` verb) and writes its results with :func:`write_section`, which replaces only that
benchmark's section (between ``<!-- bench:NAME -->`` markers) and records the command, the machine
and the date, so figures are never edited by hand. Text outside the markers (a section's notes
written by hand) is left as it is.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import re
import shlex
import sys
from pathlib import Path

DOC = Path(__file__).resolve().parents[3] / "docs" / "benchmarks.md"
BENCHES = ("pool", "mine", "shard", "crossover", "g1", "mined", "retrieval", "robustness",
           "stage3", "stage3_scale", "cotrain", "cotrain_saving", "standing")

_HEADER = """# Benchmarks

Every section below is written by the `simdex bench …` command it names; rerunning the command
replaces that section. Figures are measured on the machine the section names. Notes written by
hand (probes, decisions) live in `docs/notes/<bench>.md`, linked after their section's end, and
name the runs they measured; a rerun keeps them. The first table is generated from the sections.
"""


def machine() -> str:
    """A one-line description of this machine (CPU model, cores, memory, Python)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cpu}, {cores} cores{mem}, Python {platform.python_version()}, {platform.system()}"


def utc_stamp(when: float | None = None) -> str:
    """``YYYY-MM-DD HH:MM UTC`` of POSIX time ``when`` (default now): the documents' dates."""
    return (_dt.datetime.fromtimestamp(when, _dt.UTC) if when is not None
            else _dt.datetime.now(_dt.UTC)).strftime("%Y-%m-%d %H:%M UTC")


def write_section(name: str, body: str, command: str | None = None,
                  doc: Path | None = None, when: float | None = None) -> Path:
    """Replace the section ``name`` of the benchmarks document with ``body`` (markdown),
    dated ``when`` (a POSIX time; default now)."""
    from simdex.io import atomic_write_bytes

    doc = Path(doc or DOC)
    command = command or "simdex " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    stamp = utc_stamp(when)
    block = (f"<!-- bench:{name} -->\n{body.strip()}\n\n"
             f"*Command:* `{command}`  \n*Machine:* {machine()}  \n*Date:* {stamp}\n"
             f"<!-- /bench:{name} -->")
    text = doc.read_text() if doc.exists() else _HEADER
    pat = re.compile(rf"<!-- bench:{re.escape(name)} -->.*?<!-- /bench:{re.escape(name)} -->",
                     re.S)
    text = pat.sub(lambda _: block, text) if pat.search(text) else text.rstrip() + "\n\n" + block
    from simdex.bench.standing import with_standing

    # the "Where simdex stands" table follows every section's figures
    atomic_write_bytes(doc, (with_standing(text).rstrip() + "\n").encode())
    return doc


def add_result_args(p, work: str) -> None:
    """The options of a benchmark that keeps its results in ``<work>/results.json``."""
    p.add_argument("--work", default=work,
                   help="working directory for inputs, runs and results (reused when present)")
    p.add_argument("--quick", action="store_true", help="CI-sized smoke run")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default: all cores)")
    p.add_argument("--no-write", action="store_true", help="do not touch docs/benchmarks.md")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the section from <work>/results.json without rerunning")


def add_real_data_args(p, work: str) -> None:
    """The options of a benchmark on the bundled real data (``g1``, ``mined``)."""
    p.add_argument("--data", default=str(DOC.parents[1] / "data"),
                   help="folder with egodex_sample/ and g1_inspire_pick_bottle/")
    p.add_argument("--work", default=work,
                   help="working directory for inputs, runs and results (reused when present)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: all cores)")
    p.add_argument("--no-write", action="store_true",
                   help="print the section, do not touch docs/benchmarks.md")


def load_results(path: Path) -> dict:
    """A benchmark's ``results.json`` with its numeric keys (precision@k) back to ints."""
    import json

    def fix(d):
        if isinstance(d, dict):
            return {(int(k) if k.isdigit() else k): fix(v) for k, v in d.items()}
        if isinstance(d, list):
            return [fix(v) for v in d]
        return d

    return fix(json.loads(Path(path).read_text()))


def run_and_publish(args, name: str, run, markdown, load=None,
                    results: Path | None = None) -> int:
    """Run a benchmark (or, with ``--report-only``, reload ``<work>/results.json``), print its
    section and write it to the benchmarks document under the command that measured it.

    ``run()`` returns the results dict; ``markdown(res, figures=bool)`` renders it; ``load``
    reads a results file (default: plain JSON); ``results``: where a run's results go
    (default ``<work>/results.json``).
    """
    import json

    from simdex.io import atomic_write_bytes

    results = results or Path(args.work) / "results.json"
    if args.report_only:
        res = (load or (lambda f: json.loads(f.read_text())))(results)
    else:
        res = run()
        res["command"] = "simdex " + " ".join(sys.argv[1:])
        atomic_write_bytes(results, json.dumps(res, indent=1, default=str).encode())
    body = markdown(res, figures=not args.no_write)
    print(body)
    if not args.no_write:
        cmd = res.get("command", f"simdex bench {name} --work {args.work}")
        # a re-rendered section keeps the date of the run that measured it
        when = results.stat().st_mtime if args.report_only else None
        print(f"wrote {write_section(name, body, command=cmd, when=when)}")
    return 0


def table(rows: list[dict], cols: list[str] | None = None) -> str:
    """A markdown table from a list of dicts."""
    cols = cols or list(rows[0]) if rows else []
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |")
    return "\n".join(out)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)
