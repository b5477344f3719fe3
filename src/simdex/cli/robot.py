"""``simdex robot import|align|check|new|info``: robot demonstrations and embodiments."""

from __future__ import annotations

import sys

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
    c = ps.add_parser("check", help="check an embodiment: fingertips in the canonical wrist "
                                    "frame, joints against limits and a dataset (exit 2 on an "
                                    "error)")
    c.add_argument("embodiment", help="built-in embodiment name or embodiment TOML file")
    c.add_argument("--dataset", default=None, help="LeRobot dataset to read through it (feature "
                                                    "widths, units, joint limits)")
    c.add_argument("--pool", default=None, help="pool whose human hands give the wrist-to-tip "
                                                 "range and the PNG's human hand")
    c.add_argument("--out", default=None, metavar="PNG",
                   help="write the hand skeletons (rest, a few dataset frames, a human) here")
    add_json(c, "the check's result")
    c.set_defaults(func=_check, interrupt="none")
    n = ps.add_parser("new", help="scaffold an embodiment TOML from a URDF or MJCF model (tips, "
                                  "knuckles, joints; TODO comments for what to decide)")
    n.add_argument("model", help="URDF or MJCF file, or an embodiment TOML whose model (and "
                                 "attachments) to start from")
    n.add_argument("--dataset", default=None, help="LeRobot dataset whose info.json feature "
                                                    "names are matched to the model's joints")
    n.add_argument("--out", required=True, metavar="TOML", help="embodiment file to write")
    n.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    add_json(n, "the proposal")
    n.set_defaults(func=_new, interrupt="none")
    i = ps.add_parser("info", help="print a robot store's summary")
    i.add_argument("robot", help="robot store directory")
    add_json(i, "the store's summary")
    i.set_defaults(func=_info, interrupt="none")


def _import(args) -> int:
    from simdex.robot import RobotStore

    pool = None
    if args.align_to:  # a pool that cannot be opened stops here, before the import's work
        from simdex.pool import Pool

        pool = Pool.open(args.align_to)
    with progress_bar("robot import (shards)") as update:
        store = RobotStore.import_dataset(args.dataset, args.embodiment, args.out,
                                          engine=engine_from_args(args), progress=update,
                                          overwrite=args.overwrite)
    if pool is not None:
        from simdex.errors import SimdexError
        from simdex.robot.align import align

        try:
            align(store, pool)
        except SimdexError as e:
            raise SimdexError(f"{e} (the robot store {store.path} is imported and kept, without "
                              f"an alignment: simdex robot align {store.path} --pool "
                              f"{pool.path})") from None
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


def _check(args) -> int:
    from simdex.cli import common
    from simdex.robot.check import check_embodiment

    r = check_embodiment(args.embodiment, dataset=args.dataset, pool=args.pool, out=args.out)
    emit(args, r.to_dict(), lambda: print_check(r))
    if common.QUIET and not args.json:  # -q: the reasons still print
        for f in r.errors:
            print(f"simdex robot check: {f.code}: {f.message}", file=sys.stderr)
    return 0 if r.ok else 2


def print_check(r) -> None:
    """Per hand the rest pose in the canonical wrist frame and the joint table; the findings."""
    from rich.console import Console
    from rich.table import Table

    c = Console()
    if not c.is_terminal:  # piped: wide enough for the joint table on one line per joint
        c = Console(width=130)
    c.print(f"embodiment {r.embodiment} ({r.path or 'not loaded'})")
    lo, hi = r.human_tip_range
    for side, h in r.hands.items():
        t = Table(title=f"{side} hand at rest, canonical wrist frame (cm; x to the middle "
                        f"knuckle, y out of the palm, z to the index side)")
        for col in ("point", "x", "y", "z", "wrist distance"):
            t.add_column(col, justify="left" if col == "point" else "right")
        for kind, pts in (("knuckle", h.knuckles), ("tip", h.tips)):
            for name, p in (pts or {}).items():
                d = h.tip_distance.get(name) if kind == "tip" and h.tip_distance else None
                far = d is not None and not (0.6 * lo <= d <= 1.5 * hi)
                t.add_row(f"{kind} {name}", *(f"{v * 100:.1f}" for v in p),
                          "" if d is None else (f"[yellow]{d * 100:.1f}[/yellow]" if far
                                                else f"{d * 100:.1f}"))
        if h.tips is None:
            t.add_row("(no canonical frame)", "", "", "", "")
        c.print(t)
        if h.wrist_to_row is not None:
            c.print(f"  wrist to knuckle row {h.wrist_to_row * 100:.1f} cm; human wrist-to-tip "
                    f"{lo * 100:.1f}-{hi * 100:.1f} cm ({r.human_range_source})")
        j = Table(title=f"{side} hand joints")
        for col in ("joint", "feature[index]", "scale, offset", "limits", "in the dataset",
                    "outside"):
            j.add_column(col)
        for row in h.joints:
            lim = "none" if row.lower is None else f"{row.lower:.3g} .. {row.upper:.3g}"
            data = "" if row.data_min is None else f"{row.data_min:.3g} .. {row.data_max:.3g}"
            out = "" if row.outside is None else f"{row.outside:.0%}"
            j.add_row(row.joint, f"{row.feature}[{row.index}]", f"{row.scale:g}, {row.offset:g}",
                      lim, data, out)
        c.print(j)
    for f in r.findings:
        colour = "red" if f.severity == "error" else "yellow"
        c.print(f"[{colour}]{f.severity} {f.code}[/{colour}]: {f.message}", highlight=False)
    if r.png:
        c.print(f"wrote {r.png}")
    c.print("[green]check passed[/green]" if r.ok else
            f"[red]check failed: {len(r.errors)} error(s)[/red]")


def _new(args) -> int:
    from simdex.robot.scaffold import scaffold_embodiment

    s = scaffold_embodiment(args.model, dataset=args.dataset, out=args.out,
                            overwrite=args.overwrite)

    def human() -> None:
        from rich.console import Console
        from rich.table import Table

        c = Console()
        if not c.is_terminal:
            c = Console(width=130)
        t = Table(title=f"{len(s.bodies)} bodies, {len(s.joints)} joints in {s.model}")
        for col in ("body", "parent", "joints (type, range)"):
            t.add_column(col)
        joints: dict[str, list[str]] = {}
        for name, body, kind, rng in s.joints:
            joints.setdefault(body, []).append(
                f"{name} ({kind}" + (f", {rng[0]:.3g} .. {rng[1]:.3g})" if rng else ")"))
        for body, parent in s.bodies:
            t.add_row(body, parent, "; ".join(joints.get(body, [])))
        c.print(t)
        for side, h in s.hands.items():
            c.print(f"{side}: wrist {h.wrist}; tips "
                    + ", ".join(f"{f} {b}" for f, b in h.tips.items()))
        c.print(f"{len(s.mapped)} joint(s) mapped to dataset features; {s.todos} TODO(s) to "
                f"decide in {s.out}", highlight=False)
        for problem in s.problems:
            c.print(f"[yellow]to fix[/yellow]: {problem}", highlight=False)
        c.print(f"then: simdex robot check {s.out}" + (f" --dataset {args.dataset}"
                                                        if args.dataset else ""))

    emit(args, s.to_dict(), human)
    return 0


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
