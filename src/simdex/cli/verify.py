"""``simdex verify``: check a store or a run against the checksums written when it was made."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("verify", help="check a store or run against its checksums",
                       description="Check a store or a run: its manifest.json or run.json "
                       "against its own checksum, every file it lists against its size and "
                       "sha256, its counts against the data; name files it does not list.")
    p.add_argument("path", nargs="+", help="pool store, robot store or run directory")
    p.add_argument("--strict", action="store_true",
                   help="also fail on files the store or run does not list, and on a record "
                        "without its own checksum (written by an earlier simdex)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON document: per path, ok or the error, and unknown files")
    p.set_defaults(func=_verify, interrupt="none")


def check(path: Path, strict: bool = False) -> dict:
    """Verify one store or run (every checksum, whatever its size): ``{"path", "kind",
    "unknown": [files not listed], "sealed": bool}``; raises :class:`StoreError` naming the
    problem, and with ``strict`` also for unknown files or a record without its checksum."""
    from simdex.cascade.run import Run
    from simdex.errors import StoreError
    from simdex.store import Store

    if (path / "run.json").exists():
        obj, what, record = Run.open(path, verify=True), "run", "run.json"
    else:
        obj = Store.open(path, verify=True)
        what, record = f"{obj.manifest['kind']} store", "manifest"
    unknown = obj.unknown_files()
    if strict and unknown:
        raise StoreError(f"{path}: {len(unknown)} file(s) the {record} does not list: "
                         f"{', '.join(unknown[:5])}{' …' if len(unknown) > 5 else ''} (not part "
                         f"of the {what}; remove them)")
    if strict and not obj.sealed:
        raise StoreError(f"{path / ('run.json' if what == 'run' else 'manifest.json')}: no "
                         "self-checksum (written by an earlier simdex; "
                         + ("mine it again" if what == "run" else "rebuild the store") + ")")
    return {"path": str(path), "ok": True, "kind": what, "unknown": unknown,
            "sealed": obj.sealed}


def _verify(args) -> int:
    from simdex.cli import common
    from simdex.errors import StoreError

    bad, results = 0, []
    for path in map(Path, args.path):
        try:
            r = check(path, args.strict)
        except StoreError as e:
            results.append({"path": str(path), "ok": False, "error": str(e)})
            print(f"simdex: error: {e}", file=sys.stderr)
            bad += 1
            continue
        results.append(r)
        if not (args.json or common.QUIET):
            notes = []
            if r["unknown"]:
                u = r["unknown"]
                notes.append(f"{len(u)} file(s) not part of it, never read: "
                             f"{', '.join(u[:5])}{' …' if len(u) > 5 else ''} (--strict fails)")
            if not r["sealed"]:
                notes.append("no self-checksum: written by an earlier simdex, its counts checked "
                             "against the data")
            print(f"{path}: ok ({r['kind']}, every file matches its checksum)"
                  + "".join(f"; {n}" for n in notes))
    if args.json:
        import json

        print(json.dumps(results, indent=2))
    return 2 if bad else 0
