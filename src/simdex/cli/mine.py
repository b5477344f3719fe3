"""``simdex mine`` and ``simdex sample-random``."""

from __future__ import annotations

import argparse

from simdex.cli.common import (
    add_json,
    emit,
    nonneg_float,
    nonneg_int,
    positive_float,
    positive_int,
    progress_bar,
)


def register(sub) -> None:
    p = sub.add_parser("mine", help="mine the pool for samples like each robot anchor")
    p.add_argument("--robot", required=True, help="robot store (simdex robot import)")
    p.add_argument("--pool", required=True, help="human pool store (simdex pool build)")
    p.add_argument("--out", required=True, help="run directory (resumes if present)")
    p.add_argument("--stages", default="recall,rank,rerank",
                   help="comma-separated prefix of recall,rank,rerank (default: all three)")
    p.add_argument("--no-language", action="store_true", help="recall by pose only")
    p.add_argument("--no-pose", action="store_true", help="recall by language only")
    p.add_argument("--anchor-stride", type=positive_int, default=10,
                   help="one anchor every this many frames of each robot episode (default 10)")
    p.add_argument("--recall-k", type=positive_int, default=1000,
                   help="Stage I candidates kept per anchor after fusion")
    p.add_argument("--per-anchor", type=positive_int, default=10,
                   help="mined samples kept per anchor, one per source episode (default 10)")
    p.add_argument("--rerank-k", type=positive_int, default=30,
                   help="Stage II list length handed to Stage III")
    p.add_argument("--budget", type=positive_int, default=None,
                   help="cap on the mined subset's size in samples (the best-ranked kept)")
    p.add_argument("--rrf-k", type=nonneg_float, default=60.0,
                   help="reciprocal-rank-fusion constant of Stage I (default 60)")
    p.add_argument("--nprobe", type=positive_int, default=32,
                   help="IVF lists visited (large pools)")
    p.add_argument("--batch", type=positive_int, default=2048,
                   help="anchors per unit of work (searched at once; the resume step)")
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="seed of the generated data and sampling (default 0)")
    p.add_argument("--time-scales", default="auto", type=time_scales,
                   help="playback rates at which Stage II compares each anchor, e.g. 1,1.5,2 "
                        "(a slow robot demo played faster). Default auto: the rates the robot "
                        "store's speed ratio suggests (simdex robot align), 1 without one")
    p.add_argument("--rerank-weight", type=nonneg_float, default=0.05,
                   help="Stage III's weight when its flow rank is fused with Stage II's rank "
                        "(Stage II's is 1; default 0.05: flow breaks near-ties; raise it when "
                        "clips carry the task, e.g. real video on both sides)")
    p.add_argument("--flow", type=flow_setting, action="append", default=[], metavar="NAME=VALUE",
                   help="a Stage III descriptor setting (simdex.cascade.flow.FlowConfig), "
                        "repeatable: e.g. --flow hands=0.1 --flow pyramid=true "
                        "--flow ego_motion=homography")
    p.add_argument("--keep-idle", action="store_true",
                   help="also mine idle anchors and idle human windows (hands barely moving; "
                        "left out by default, see simdex.cascade.idle)")
    p.add_argument("--max-anchor-share", type=positive_float, default=0.05, metavar="SHARE",
                   help="no mined sample serves more than this share of the anchors (hubs); "
                        "their places go to the next candidates. 1 turns the cap off "
                        "(default 0.05)")
    p.add_argument("--hub", choices=("none", "csls", "mp"), default=None,
                   help="hub correction of Stage II's distances before ranking: csls (local "
                        "scaling), mp (mutual proximity) or none (default: MineConfig's)")
    p.add_argument("--hub-k", type=int, default=10,
                   help="nearest anchors of a pool window's local scale (default 10)")
    p.add_argument("--relative-distances", action=argparse.BooleanOptionalAction, default=None,
                   help="Stage II compares components as |a-x| / (|a|+|x|), so stillness is "
                        "not close to every slow anchor (default: MineConfig's)")
    p.add_argument("--finger-motion", action=argparse.BooleanOptionalAction, default=None,
                   help="Stage II compares the finger trajectory less its first frame (how "
                        "the fingers move, not the grip; default: MineConfig's)")
    p.add_argument("--skip-episode-starts", action=argparse.BooleanOptionalAction,
                   default=None,
                   help="leave out the pool windows that start before their episode's hands "
                        "settle (simdex.cascade.idle.episode_start; default: MineConfig's)")
    p.add_argument("--max-pool-share", type=positive_float, default=0.05, metavar="SHARE",
                   help="the mined subset holds at most this share of the pool's samples, the "
                        "best-ranked kept (the paper mines under 5 %%). 1 turns the cap off "
                        "(default 0.05)")
    p.add_argument("--no-align", action="store_true",
                   help="ignore the robot store's alignment (simdex robot align)")
    p.add_argument("--allow-stale-align", action="store_true",
                   help="apply the robot store's alignment even though it was fitted to another "
                        "pool, or to this one before it changed (default: refuse)")
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="ray: the pool in shards held by Ray actors (same output)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (default: start a local instance)")
    p.add_argument("--shards", type=positive_int, default=2, help="pool shards for --engine ray")
    p.add_argument("--overwrite", action="store_true",
                   help="replace what --out holds even if it is not a run (the old contents "
                        "stay readable until the new run is complete)")
    p.add_argument("--index-dir", default="pool", metavar="DIR",
                   help="where Stage I's pose indexes are kept between runs (default: "
                        "POOL/indexes; 'none' builds them in memory each time)")
    p.add_argument("--rebuild-index", action="store_true",
                   help="build the pose indexes anew even if a valid saved set exists")
    p.add_argument("--codes", choices=["float16", "float32"], default="float16",
                   help="how the pose indexes store the pool's descriptors (float16: half "
                        "the memory; default float16)")
    add_json(p, "run.json")
    p.set_defaults(func=_mine)

    r = sub.add_parser("sample-random", help="an equal-size random baseline in the mined schema")
    r.add_argument("--pool", required=True, help="human pool store")
    r.add_argument("--count", type=nonneg_int, required=True,
                   help="samples to draw (e.g. the size of a mined subset)")
    r.add_argument("--seed", type=nonneg_int, default=0, help="sampling seed (default 0)")
    r.add_argument("--out", required=True, help="run directory to write")
    r.add_argument("--overwrite", action="store_true",
                   help="replace what --out holds even if it is not a run (the old contents "
                        "stay readable until the new run is complete)")
    add_json(r, "run.json")
    r.set_defaults(func=_random, interrupt="none")


def flow_setting(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of a FlowConfig field, the value typed like the field (an argparse type)."""
    import argparse
    import dataclasses

    from simdex.cascade.flow import FlowConfig

    name, sep, value = text.partition("=")
    types = {f.name: type(getattr(FlowConfig(), f.name)) for f in dataclasses.fields(FlowConfig)}
    if not sep or name not in types:
        raise argparse.ArgumentTypeError(f"{text!r}: want NAME=VALUE with NAME one of "
                                         f"{', '.join(types)}")
    kind = types[name]
    try:
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return name, value.lower() in ("true", "1")
        if kind is tuple:
            return name, tuple(int(v) for v in value.split(","))
        return name, kind(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a {kind.__name__}"
                                         ) from None


def time_scales(text: str):
    """``auto`` or comma-separated rates in [0.25, 4] (an argparse type)."""
    import argparse

    if text.strip() == "auto":
        return "auto"
    try:
        rates = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto' or rates like 1,1.5,2"
                                         ) from None
    if not rates or len(set(rates)) != len(rates) or not all(0.25 <= r <= 4 for r in rates):
        raise argparse.ArgumentTypeError(f"{text!r}: rates must be distinct, in [0.25, 4]")
    return rates


def _mine(args) -> int:
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig

    hub = {k: v for k, v in (("hub", args.hub), ("relative_distances", args.relative_distances),
                             ("skip_episode_starts", args.skip_episode_starts),
                             ("finger_motion", args.finger_motion))
           if v is not None}
    cfg = MineConfig(
        **hub, hub_k=args.hub_k,
        time_scales=args.time_scales, align=not args.no_align,
        allow_stale_align=args.allow_stale_align, keep_idle=args.keep_idle,
        rerank_weight=args.rerank_weight, flow=dict(args.flow) or None,
        max_anchor_share=None if args.max_anchor_share >= 1 else args.max_anchor_share,
        max_pool_share=None if args.max_pool_share >= 1 else args.max_pool_share,
        stages=tuple(s.strip() for s in args.stages.split(",") if s.strip()),
        anchor_stride=args.anchor_stride, per_anchor=args.per_anchor, rerank_k=args.rerank_k,
        budget=args.budget, batch=args.batch,
        recall=RecallConfig(recall_k=args.recall_k, rrf_k=args.rrf_k, nprobe=args.nprobe,
                            use_pose=not args.no_pose, use_language=not args.no_language,
                            seed=args.seed, codes=args.codes))
    index_dir = None if args.index_dir == "none" else args.index_dir
    with progress_bar("mine") as update:
        def report(stage: str, done: int, total: int) -> None:
            update(done, total)

        if args.engine == "ray":
            from simdex.cascade.mine_ray import mine_distributed

            run = mine_distributed(args.robot, args.pool, args.out, cfg, address=args.address,
                                   shards=args.shards, progress=report,
                                   overwrite=args.overwrite)
        else:
            run = mine(args.robot, args.pool, args.out, cfg, progress=report,
                       overwrite=args.overwrite, index_dir=index_dir,
                       rebuild_index=args.rebuild_index)
    emit(args, run, lambda: print_run(args.out, run))
    return 0


def _random(args) -> int:
    from simdex.cascade.mine import sample_random

    run = sample_random(args.pool, args.count, args.seed, args.out, overwrite=args.overwrite)
    emit(args, run, lambda: print(f"{run['counts']['mined']:,} random samples written to "
                                  f"{args.out}/mined.parquet"))
    return 0


def print_run(out: str, run: dict, top: int = 3, anchors: int = 6) -> None:
    """For a few anchors (one per robot episode, those with video first) the top human samples,
    with task and the score of every stage."""
    import pyarrow.parquet as pq
    from rich.console import Console
    from rich.table import Table

    c = Console()
    counts = run["counts"]
    c.print(f"[bold]{out}[/bold]: {counts['anchors']:,} anchors, {counts['mined']:,} mined "
            f"samples; time " + ", ".join(f"{k} {v:.1f}s" for k, v in run["time_s"].items()))
    idle, hubs = run.get("idle"), run.get("hubness")
    if idle:
        c.print(f"idle anchors {'left out' if idle['skipped'] else 'kept'}: "
                f"{idle['idle_anchors']:,} of {idle['anchors_total']:,}; idle pool windows "
                f"{'not indexed' if idle['skipped'] else 'indexed'}: {idle['idle_pool_samples']:,}")
    if hubs:
        b, a = hubs["before"], hubs["after"]
        c.print(f"hubs: the most-chosen sample served {b['max_share']:.1%} of the anchors "
                f"(k-occurrence skewness {b['skewness']:.1f}); mined with a cap of "
                f"{hubs['cap'] or 'no'} anchors: {a['max_share']:.1%} ({a['skewness']:.1f})")
    aligned = run["inputs"]["robot"].get("aligned_to")
    c.print(f"robot store read {'aligned to ' + aligned if aligned else 'as imported'}; "
            f"time scales {', '.join(f'{r:g}' for r in run.get('time_scales', [1.0]))}")
    cand = pq.read_table(f"{out}/candidates.parquet").to_pylist()
    tasks = pq.read_table(f"{run['inputs']['pool']['path']}/episodes.parquet",
                          columns=["task"]).column("task").to_pylist()
    r_video = pq.read_table(f"{run['inputs']['robot']['path']}/episodes.parquet",
                            columns=["has_video"]).column("has_video").to_pylist()
    stages = run["config"]["stages"]
    final = stages[-1]
    score = {(r["anchor_episode"], r["anchor_frame"], r["episode"], r["start_frame"],
              r["stage"]): r for r in cand}
    frames: dict[int, list[int]] = {}
    for r in cand:
        if r["stage"] == final:
            frames.setdefault(r["anchor_episode"], []).append(r["anchor_frame"])
    order = sorted(frames, key=lambda e: (not r_video[e], e))[:anchors]
    t = Table(title=f"top {top} human samples per anchor after '{final}'")
    for col in ("anchor (episode:frame)", "rank", "human episode:frame", "human task",
                *stages):
        t.add_column(col)
    for e in order:
        mid = sorted(set(frames[e]))[len(set(frames[e])) // 2]
        rows = sorted((r for r in cand if r["stage"] == final and r["anchor_episode"] == e
                       and r["anchor_frame"] == mid), key=lambda r: r["rank"])[:top]
        for r in rows:
            key = (e, mid, r["episode"], r["start_frame"])
            cells = []
            for st in stages:
                x = score.get(key + (st,))
                if x is None:
                    cells.append("")
                elif st == "rerank" and x["no_video"]:
                    cells.append("no video")
                else:
                    cells.append(f"#{x['rank']} ({x['score']:.3g})")
            t.add_row(f"{e}:{mid}", str(r["rank"]), f"{r['episode']}:{r['start_frame']}",
                      tasks[r["episode"]], *cells)
    c.print(t)
