"""``simdex bench NAME``: benchmarks that write their section of docs/benchmarks.md."""

from __future__ import annotations

import importlib


def register(sub) -> None:
    from simdex.bench import BENCHES

    p = sub.add_parser("bench", help="run a benchmark and write docs/benchmarks.md")
    bs = p.add_subparsers(dest="bench", required=True, metavar="NAME")
    for name in BENCHES:
        try:
            mod = importlib.import_module(f"simdex.bench.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"simdex.bench.{name}":
                continue
            raise
        mod.register(bs)
