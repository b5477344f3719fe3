"""``simdex curate``: reject human samples of a mined run; export, train, report and view honour
it (:mod:`simdex.curation`)."""

from __future__ import annotations

from simdex.cli.common import add_json, emit


def register(sub) -> None:
    p = sub.add_parser(
        "curate", help="reject mined human samples (episodes, windows, tasks) of a run",
        description="Reject human samples of a mined run: the rejections are kept in the run's "
        "curation.json (recorded in run.json), and mined.parquet is chosen again with each "
        "anchor's next candidates in the rejected places (the hub cap's rule). "
        "candidates.parquet never changes; --clear gives back the mined subset byte for byte.")
    p.add_argument("run", help="run directory (simdex mine)")
    p.add_argument("--reject", nargs="+", default=[], metavar="EPISODE[:FRAME]",
                   help="pool episode ids (every window of it), or EPISODE:FRAME for the one "
                        "window starting at FRAME")
    p.add_argument("--reject-file", default=None, metavar="FILE",
                   help="a text file of rejections: one 'EPISODE[:FRAME] [reason]' or "
                        "'task: TEXT' per line, '#' comments")
    p.add_argument("--reject-task", action="append", default=[], metavar="TEXT",
                   help="every episode of this task (exact text, as the report shows it)")
    p.add_argument("--reason", default=None,
                   help="why (kept with the rejections given on this command line)")
    p.add_argument("--unreject", nargs="+", default=[], metavar="EPISODE[:FRAME]",
                   help="take these rejections back")
    p.add_argument("--clear", action="store_true",
                   help="take every rejection back: the mined subset as mined")
    p.add_argument("--list", action="store_true",
                   help="list the rejections and what each covers (changes nothing)")
    add_json(p, "the curation summary (or the list)")
    p.set_defaults(func=_curate, interrupt="rerun")


def _curate(args) -> int:
    from simdex.curation import (
        Rejection,
        curate,
        curation_note,
        list_rejections,
        read_reject_file,
    )
    from simdex.errors import SimdexError

    reject = [Rejection.parse(s, args.reason) for s in args.reject]
    reject += [Rejection(task=t, reason=args.reason) for t in args.reject_task]
    if args.reject_file:
        reject += read_reject_file(args.reject_file)
    unreject = [Rejection.parse(s) for s in args.unreject]
    if args.list:
        if reject or unreject or args.clear:
            raise SimdexError("--list changes nothing: give it alone")
        rows = list_rejections(args.run)
        emit(args, rows, lambda: _print_list(args.run, rows, curation_note(args.run)))
        return 0
    summary = curate(args.run, reject, unreject=unreject, clear=args.clear)
    note = curation_note(args.run)
    emit(args, summary, lambda: print(note or f"{args.run}: no rejections: "
                                      f"{summary['mined']} samples, as mined"))
    return 0


def _print_list(run, rows: list[dict], note: str | None) -> None:
    if not rows:
        print(f"{run}: no rejections")
        return
    for r in rows:
        why = f"  ({r['reason']})" if r.get("reason") else ""
        print(f"{r['label']}: {r['candidates']} candidate windows, {r['mined']} of them "
              f"mined{why}")
    if note:
        print(note)


def announce(run) -> None:
    """Say on stderr (unless -q) how a run's curation changed its mined subset; a
    ``curation.json`` that is nonsense or changed since it was applied stops the verb (one
    line naming the file and the field)."""
    import sys

    from simdex.cli import common
    from simdex.curation import curation_note

    note = curation_note(run) if run is not None else None
    if note and not common.QUIET:
        print(note, file=sys.stderr)
