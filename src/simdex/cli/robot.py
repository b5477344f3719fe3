"""``simdex robot import|info``: LeRobot demonstrations into a robot store."""

from __future__ import annotations

import json

from simdex.cli.common import add_engine_args, engine_from_args, progress_bar


def register(sub) -> None:
    p = sub.add_parser("robot", help="import and inspect robot demonstrations")
    ps = p.add_subparsers(dest="robot_verb", required=True, metavar="ACTION")
    b = ps.add_parser("import", help="import a LeRobot v2.1/v3.0 dataset into a robot store")
    b.add_argument("dataset", help="LeRobot dataset root (meta/info.json, data/, videos/)")
    b.add_argument("--embodiment", required=True,
                   help="built-in embodiment name (e.g. g1_inspire) or embodiment TOML file")
    b.add_argument("--out", required=True, help="robot store directory (resumes if present)")
    add_engine_args(b)
    b.add_argument("--overwrite", action="store_true",
                   help="replace what --out holds even if it is not a robot store (the old "
                        "contents stay readable until the new store is complete)")
    b.set_defaults(func=_import)
    i = ps.add_parser("info", help="print a robot store's summary")
    i.add_argument("robot")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=_info)


def _import(args) -> int:
    from simdex.robot import RobotStore

    with progress_bar("robot import (shards)") as update:
        store = RobotStore.import_dataset(args.dataset, args.embodiment, args.out,
                                          engine=engine_from_args(args), progress=update,
                                          overwrite=args.overwrite)
    print_summary(store.summary())
    st = store.import_stats
    if st:
        print(f"imported {st['frames']:,} frames in {st['seconds']:.1f} s "
              f"({st['frames_per_s']:,.0f} frames/s)")
    return 0


def _info(args) -> int:
    from simdex.robot import RobotStore

    s = RobotStore.open(args.robot).summary()
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print_summary(s)
    return 0


def print_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    c = Console()
    t = Table(title=f"robot store {s['path']}", show_header=False)
    t.add_row("source", s["source_root"])
    t.add_row("embodiment", s["embodiment"])
    t.add_row("episodes", f"{s['episodes']:,}")
    t.add_row("frames / hours", f"{s['frames']:,} / {s['hours']:.3f} h")
    t.add_row("samples", f"{s['samples']:,}")
    t.add_row("robot-specific dims", f"{s['robot_dims']} of 46")
    t.add_row("with video", str(s["with_video"]))
    t.add_row("instructions", "; ".join(s["instructions"]))
    t.add_row("skipped episodes", str(len(s["errors"])))
    c.print(t)
    for e in s["errors"]:
        c.print(f"  [yellow]{e['path']}[/yellow]: {e['reason']}")
