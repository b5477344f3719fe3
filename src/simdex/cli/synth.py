"""``simdex synth egodex|pool|skills``, and ``synth robot`` from :mod:`simdex.cli.synth_robot`."""

from __future__ import annotations

from simdex.cli.common import add_json, emit, nonneg_int, positive_int, progress_bar


def register(sub) -> None:
    p = sub.add_parser("synth", help="generate synthetic episodes and pools")
    ps = p.add_subparsers(dest="synth_verb", required=True, metavar="ACTION")

    e = ps.add_parser("egodex", help="write synthetic episodes in the EgoDex HDF5 layout")
    e.add_argument("--out", required=True, help="directory for <skill>/<i>.hdf5 (+ .mp4)")
    e.add_argument("--episodes", type=positive_int, default=28,
                   help="episodes in all, shared round-robin among the skills (default 28)")
    _common(e)
    e.add_argument("--video", action="store_true", help="also render <i>.mp4 from the camera")
    add_json(e, "the files written")
    e.set_defaults(func=_egodex, interrupt="rerun")

    q = ps.add_parser("pool", help="write a pool store of synthetic episodes directly (no HDF5)")
    q.add_argument("--samples", type=positive_int, required=True, help="window samples in the pool")
    q.add_argument("--out", required=True, help="pool directory to write (resumes if present)")
    q.add_argument("--workers", type=positive_int, default=None,
                   help="worker processes (default: all)")
    _common(q)
    add_json(q, "the pool's summary")
    q.set_defaults(func=_pool)

    k = ps.add_parser("skills", help="list the skill library")
    k.set_defaults(func=_skills, interrupt="none")

    try:
        from simdex.cli import synth_robot
    except ModuleNotFoundError as err:
        if err.name != "simdex.cli.synth_robot":
            raise
    else:
        synth_robot.register(ps)


def _common(p) -> None:
    p.add_argument("--skills", nargs="+", default=None, metavar="SKILL",
                   help="skills to generate (default: all; see `simdex synth skills`)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="master seed (default 0)")
    p.add_argument("--frames", type=positive_int, nargs=2, default=(90, 240),
                   metavar=("MIN", "MAX"),
                   help="episode length range in frames at 30 Hz (default 90 240)")


def _config(args, **kw):
    from simdex.synth import SynthConfig

    return SynthConfig(seed=args.seed, skills=tuple(args.skills or ()),
                       frames=(args.frames[0], args.frames[1]), **kw)


def _egodex(args) -> int:
    from simdex.synth import write_egodex

    cfg = _config(args, episodes=args.episodes, video=args.video)
    with progress_bar("synth egodex (episodes)") as update:
        files = write_egodex(args.out, cfg, progress=update)
    emit(args, {"out": str(args.out), "episodes": [str(f) for f in files]},
         lambda: print(f"wrote {len(files)} episodes under {args.out}"))
    return 0


def _pool(args) -> int:
    from simdex.cli.pool import print_summary
    from simdex.synth import synth_pool

    with progress_bar("synth pool (shards)") as update:
        pool = synth_pool(args.out, args.samples, _config(args), workers=args.workers,
                          progress=update)
    emit(args, pool.summary(), lambda: print_summary(pool.summary()))
    return 0


def _skills(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from simdex.synth import SKILLS

    t = Table(title="synthetic skills")
    for col in ("task", "grips (dominant, support)", "seconds", "llm_type", "example"):
        t.add_column(col)
    for s in SKILLS.values():
        t.add_row(s.name, ", ".join(s.grips), f"{s.duration:.1f}", s.llm_type,
                  s.templates[0][0].format(obj=s.objects[0], surface="table"))
    Console().print(t)
    return 0
