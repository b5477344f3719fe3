"""``simdex robot import|info``: LeRobot demonstrations into a robot store."""

from __future__ import annotations

from simdex.cli.common import (
    add_engine_args,
    add_json,
    emit,
    engine_from_args,
    nonneg_float,
    nonneg_int,
    progress_bar,
)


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
    b.add_argument("--align-to", metavar="POOL", default=None,
                   help="then fit the alignment to this pool (as simdex robot align)")
    add_json(b, "the store's summary and import figures")
    b.set_defaults(func=_import)
    a = ps.add_parser("align", help="fit a robot store's hands to a pool's human hands "
                                    "(wrist offset, rotation, scale; speed ratio)")
    a.add_argument("robot", help="robot store (simdex robot import)")
    a.add_argument("--pool", default=None, help="the pool it will be mined against (required "
                                                 "unless --clear)")
    a.add_argument("--rotation-limit", type=nonneg_float, default=None, metavar="DEG",
                   help="largest wrist-frame rotation the fit may use (default 35)")
    a.add_argument("--seed", type=nonneg_int, default=0, help="seed of the pool sample")
    a.add_argument("--clear", action="store_true", help="remove the alignment instead")
    add_json(a, "the fitted alignment")
    a.set_defaults(func=_align, interrupt="none")
    i = ps.add_parser("info", help="print a robot store's summary")
    i.add_argument("robot", help="robot store directory")
    add_json(i, "the store's summary")
    i.set_defaults(func=_info, interrupt="none")


def _import(args) -> int:
    from simdex.robot import RobotStore

    with progress_bar("robot import (shards)") as update:
        store = RobotStore.import_dataset(args.dataset, args.embodiment, args.out,
                                          engine=engine_from_args(args), progress=update,
                                          overwrite=args.overwrite)
    if args.align_to:
        from simdex.robot.align import align

        align(store, args.align_to)
    st = store.import_stats

    def human() -> None:
        print_summary(store.summary())
        if st:
            print(f"imported {st['frames']:,} frames in {st['seconds']:.1f} s "
                  f"({st['frames_per_s']:,.0f} frames/s)")

    emit(args, {**store.summary(), "import": st}, human)
    return 0


def _align(args) -> int:
    from dataclasses import replace

    from simdex.robot import RobotStore
    from simdex.robot.align import AlignSettings, align

    store = RobotStore.open(args.robot)
    if args.clear:
        store.set_alignment(None)
        print(f"{args.robot}: alignment removed")
        return 0
    if args.pool is None:
        from simdex.errors import SimdexError

        raise SimdexError("simdex robot align: --pool is required (the pool to align to)")
    settings = AlignSettings(seed=args.seed)
    if args.rotation_limit is not None:
        settings = replace(settings, rotation_limit_deg=args.rotation_limit)
    a = align(store, args.pool, settings)
    emit(args, a.to_dict(), lambda: print_alignment(a.to_dict()))
    return 0


def print_alignment(a: dict) -> None:
    """The fitted transform per hand, the residuals and the speed ratio."""
    from rich.console import Console
    from rich.table import Table

    from simdex.robot.align import Alignment

    t = Table(title=f"alignment to {a['pool'].get('path', '?')}")
    for col in ("hand", "offset (cm)", "rotation", "scale", "fingertip residual",
                "iterations", "notes"):
        t.add_column(col)
    for side, h in Alignment.from_dict(a).hands.items():
        t.add_row(side, ", ".join(f"{v * 100:.2f}" for v in h.offset), f"{h.rotation_deg:.1f}°",
                  f"{h.scale:.3f}", f"{h.residual_before * 1000:.1f} → "
                  f"{h.residual_after * 1000:.1f} mm", str(h.iterations),
                  ", ".join(h.problems()) or "ok")
    c = Console()
    c.print(t)
    r = a.get("speed_ratio")
    c.print("speed ratio (human / robot moving wrist speed): "
            + ("unknown (too few moving frames)" if r is None else f"{r:.2f}"))


def _info(args) -> int:
    from simdex.robot import RobotStore

    s = RobotStore.open(args.robot).summary()
    emit(args, s, lambda: print_summary(s))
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
    t.add_row("skipped or flagged inputs", str(len(s["errors"])))
    c.print(t)
    if s.get("fps_source") is not None:  # plain print: a table cell would wrap it
        rate = s.get("resampled") or f"{s['fps_source']:g} fps (no resampling)"
        print(f"frame rate: {rate}")
    if s.get("alignment"):
        print_alignment(s["alignment"])
    else:
        c.print("alignment: none (simdex robot align ROBOT --pool POOL)")
    for e in s["errors"]:
        c.print(f"  [yellow]{e['path']}[/yellow]: {e['reason']}")
