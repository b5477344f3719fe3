"""``simdex verify``: check a store or a run against the checksums written when it was made."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("verify", help="check a store or run against its checksums")
    p.add_argument("path", nargs="+", help="pool store, robot store or run directory")
    p.set_defaults(func=_verify)


def _verify(args) -> int:
    from simdex.cascade.run import Run
    from simdex.errors import StoreError
    from simdex.store import Store

    bad = 0
    for path in map(Path, args.path):
        try:
            if (path / "run.json").exists():
                Run.open(path, verify=True)
                what = "run"
            else:
                what = f"{Store.open(path, verify=True).manifest['kind']} store"
        except StoreError as e:
            print(f"simdex: error: {e}", file=sys.stderr)
            bad += 1
            continue
        print(f"{path}: ok ({what}, every file matches its checksum)")
    return 2 if bad else 0
