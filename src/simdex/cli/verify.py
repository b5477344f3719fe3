"""``simdex verify``: check a store or a run against the checksums written when it was made."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("verify", help="check a store or run against its checksums")
    p.add_argument("path", nargs="+", help="pool store, robot store or run directory")
    p.add_argument("--json", action="store_true",
                   help="print one JSON document: per path, ok or the error")
    p.set_defaults(func=_verify, interrupt="none")


def _verify(args) -> int:
    from simdex.cascade.run import Run
    from simdex.cli import common
    from simdex.errors import StoreError
    from simdex.store import Store

    bad, results = 0, []
    for path in map(Path, args.path):
        try:
            if (path / "run.json").exists():
                Run.open(path, verify=True)
                what = "run"
            else:
                what = f"{Store.open(path, verify=True).manifest['kind']} store"
        except StoreError as e:
            results.append({"path": str(path), "ok": False, "error": str(e)})
            print(f"simdex: error: {e}", file=sys.stderr)
            bad += 1
            continue
        results.append({"path": str(path), "ok": True, "kind": what})
        if not (args.json or common.QUIET):
            print(f"{path}: ok ({what}, every file matches its checksum)")
    if args.json:
        import json

        print(json.dumps(results, indent=2))
    return 2 if bad else 0
