"""``simdex report``: a static HTML page of a mining run."""

from __future__ import annotations

from simdex.cli.common import add_json, emit, positive_int, progress_bar


def register(sub) -> None:
    p = sub.add_parser("report", help="write a static HTML report of a mining run")
    p.add_argument("run", help="run directory (simdex mine or sample-random)")
    p.add_argument("--out", required=True, help="report directory (index.html and PNGs)")
    p.add_argument("--anchors", type=positive_int, default=None,
                   help="anchors shown in detail, spread over the robot tasks "
                        "(default: --per-task per robot task)")
    p.add_argument("--per-task", type=positive_int, default=3,
                   help="anchors per robot task when --anchors is not given (default 3)")
    p.add_argument("--pool", default=None, help="pool store, if moved since the run")
    p.add_argument("--robot", default=None, help="robot store, if moved since the run")
    rec = p.add_mutually_exclusive_group()
    rec.add_argument("--recording", default=None, metavar="FILE.rrd",
                     help="the run's Rerun recording to link (default: RUN.rrd beside the run, "
                          "where simdex view writes it, if present)")
    rec.add_argument("--with-recording", action="store_true",
                     help="write the recording into the report folder and link it (needs "
                          "pip install 'simdex[view]')")
    add_json(p, "the page's path and figure count")
    p.set_defaults(func=_report, interrupt="rerun")


def _report(args) -> int:
    from simdex.cli.curate import announce
    from simdex.errors import SimdexError
    from simdex.report.page import write_report

    if args.anchors is not None and args.anchors < 1 or args.per_task < 1:
        raise SimdexError("--anchors and --per-task must be positive")
    announce(args.run)
    with progress_bar("report (anchors drawn)") as update:
        index = write_report(args.run, args.out, anchors=args.anchors, per_task=args.per_task,
                             pool=args.pool, robot=args.robot, progress=update,
                             recording=True if args.with_recording else args.recording)
    figures = len(list(index.parent.glob("fig-*.png")))
    emit(args, {"index": str(index), "figures": figures}, lambda: print(index))
    return 0
