"""``simdex pool build|info``."""

from __future__ import annotations

from simdex.cli.common import add_engine_args, add_json, emit, engine_from_args, progress_bar


def register(sub) -> None:
    p = sub.add_parser("pool", help="build and inspect human pools")
    ps = p.add_subparsers(dest="pool_verb", required=True, metavar="ACTION")
    b = ps.add_parser("build", help="build a pool store from EgoDex episodes under ROOT")
    b.add_argument("root", help="directory walked for <N>.hdf5 episodes")
    b.add_argument("--out", required=True, help="pool directory to write (resumes if present)")
    add_engine_args(b)
    b.add_argument("--overwrite", action="store_true",
                   help="replace what --out holds even if it is not a pool (the old contents "
                        "stay readable until the new pool is complete)")
    add_json(b, "the pool's summary")
    b.set_defaults(func=_build)
    a = ps.add_parser("add", help="append the EgoDex episodes under ROOT... to a pool (those "
                                  "already in it are skipped)")
    a.add_argument("pool", help="pool store directory to grow")
    a.add_argument("roots", nargs="+", metavar="ROOT",
                   help="directories walked for <N>.hdf5 episodes")
    add_engine_args(a)
    add_json(a, "what was added and skipped, and the grown pool's summary")
    a.set_defaults(func=_add)  # the pool is unchanged until the end; read shards are kept
    i = ps.add_parser("info", help="print a pool's summary")
    i.add_argument("pool", help="pool store directory")
    add_json(i, "the pool's summary")
    i.set_defaults(func=_info, interrupt="none")


def _build(args) -> int:
    from simdex.pool import Pool

    with progress_bar("pool build (shards)") as update:
        pool = Pool.build(args.root, args.out, engine=engine_from_args(args), progress=update,
                          overwrite=args.overwrite)
    emit(args, pool.summary(), lambda: print_summary(pool.summary()))
    return 0


def _add(args) -> int:
    from simdex.pool import Pool

    with progress_bar("pool add (shards)") as update:
        pool, rep = Pool.add(args.pool, args.roots, engine=engine_from_args(args),
                             progress=update)
    out = {"added": rep["added"], "skipped": [dict(path=p, reason=r) for p, r in rep["skipped"]],
           "rejected": [dict(path=p, reason=r) for p, r in rep["rejected"]],
           "summary": pool.summary()}

    def show() -> None:
        print(f"{pool.path}: {len(rep['added'])} episode(s) added, {len(rep['skipped'])} "
              f"skipped (already in the pool), {len(rep['rejected'])} rejected")
        for p, r in rep["skipped"][:10]:
            print(f"  skipped: {p}: {r}")
        print_summary(out["summary"])

    emit(args, out, show)
    return 0


def _info(args) -> int:
    from simdex.pool import Pool

    s = Pool.open(args.pool).summary()
    emit(args, s, lambda: print_summary(s))
    return 0


def print_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    c = Console()
    t = Table(title=f"pool {s['path']}", show_header=False)
    t.add_row("episodes", f"{s['episodes']:,} ({s['short_episodes']} shorter than a window)")
    t.add_row("frames / hours", f"{s['frames']:,} / {s['hours']:.3f} h")
    t.add_row("samples", f"{s['samples']:,}")
    t.add_row("valid frames (left / right)", f"{s['valid_left']:.1%} / {s['valid_right']:.1%}")
    t.add_row("valid samples (left / right)",
              f"{s['samples_valid_left']:.1%} / {s['samples_valid_right']:.1%}")
    t.add_row("with video", str(s["with_video"]))
    t.add_row("without confidences (flagged)", str(s["without_confidences"]))
    t.add_row("tasks", ", ".join(f"{k} ({v})" for k, v in s["tasks"].items()))
    t.add_row("skipped or flagged inputs", str(len(s["errors"])))
    if s.get("grown_from"):
        t.add_row("grown by pool add from", f"{s['grown_from']['n_episodes']:,} episodes")
    for ix in s.get("indexes", []):
        kinds = ", ".join(f"{n} {k}" for n, k in ix["parts"].items())
        t.add_row("saved pose index", f"{ix['dir']}: {kinds} ({ix['bytes'] / 2**20:,.1f} MiB)")
    c.print(t)
    for e in s["errors"]:
        c.print(f"  [yellow]{e['path']}[/yellow]: {e['reason']}")
