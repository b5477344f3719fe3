"""``simdex bench crossover``: the cascade against both peers at 10K, 100K and 1M pool samples.

Issue 18, item 7 ("small pools too"): the cascade (Stage I recall + Stage II rank,
:func:`simdex.cascade.mine.mine`) must be faster than the Behavior Retrieval-style exhaustive
search and the STRAP-style subsequence DTW (:mod:`simdex.bench.peers`) at every pool size from
10K samples up, not only at scale. Every size is measured in the same run, on the same anchors:

- pools: ``simdex.synth.synth_pool(work/"pool-<n>", n, SynthConfig(seed=0))``, reused when
  present;
- anchors: the real G1 + Inspire demonstrations in ``data/g1_inspire_pick_bottle`` imported into
  a robot store (as ``tests/conftest.py`` does), one anchor every ``stride`` frames, the stride
  whose moving anchors come nearest to ``--anchors`` (the peers get exactly the cascade's
  anchors, :func:`simdex.cascade.mine.anchor_batches`).

Each timing is one call from the store paths (open the stores, build or load what it needs,
search, and for the cascade write its run) in a process that has imported its modules already.
The cascade is timed pose-only and with language, each on a first run (``rebuild_index``: the
pose index is built and persisted under ``<pool>/indexes``) and a second run (the index loaded).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

from simdex.bench import DOC, table, write_section
from simdex.io import atomic_write_bytes

CASCADE = (("cascade pose-only, first run (index built)", False, True),
           ("cascade pose-only, second run (index loaded)", False, False),
           ("cascade pose + language, first run (index built)", True, True),
           ("cascade pose + language, second run (index loaded)", True, False))
EXHAUSTIVE = "exhaustive all-pairs (Behavior Retrieval-style)"
DTW = "subsequence DTW (STRAP-style)"
REFERENCE = CASCADE[1][0]
"""The cascade row the peers' ratios are taken against: pose-only with its index loaded, the
cascade as it is run on a pool it has seen (the first-run rows say what building costs)."""
DTW_CELLS = 400_000_000
"""Largest STRAP cost tensor (anchors × 31 × episodes × frames, float32) per block: ~1.6 GB."""


def register(sub) -> None:
    p = sub.add_parser("crossover", help="cascade vs exhaustive and DTW peers at 10K-1M samples")
    p.add_argument("--sizes", default="10000,100000,1000000",
                   help="pool sizes in window samples, comma-separated")
    p.add_argument("--anchors", type=int, default=59, help="anchors (the nearest stride's count)")
    p.add_argument("--dtw-anchors", type=int, default=None,
                   help="at pools of --dtw-subset-from samples or more, run DTW on the first "
                        "this many anchors and scale per anchor (default: all of them)")
    p.add_argument("--dtw-subset-from", type=int, default=1_000_000,
                   help="smallest pool where --dtw-anchors applies")
    p.add_argument("--work", default="out/bench/crossover", help="pools, robot store and runs")
    p.add_argument("--data", default=str(DOC.parents[1] / "data" / "g1_inspire_pick_bottle"),
                   help="the G1 + Inspire LeRobot dataset the anchors come from")
    p.add_argument("--workers", type=int, default=2, help="processes for building the pools")
    p.add_argument("--no-write", action="store_true", help="print, do not touch the doc")
    p.set_defaults(func=_run)


def g1_robot(work: Path, data: Path):
    """The real G1 + Inspire robot store ``work/robot`` (imported once, then reopened)."""
    from simdex.errors import SimdexError
    from simdex.robot import RobotStore

    try:
        return RobotStore.open(work / "robot")
    except (SimdexError, OSError):
        return RobotStore.import_dataset(data, "g1_inspire", work / "robot", workers=1,
                                         overwrite=True)


def pick_stride(robot, anchors: int) -> tuple[int, np.ndarray]:
    """The anchor stride whose (moving) anchors number nearest ``anchors``, and those anchors."""
    from simdex.cascade.mine import MineConfig, anchor_batches

    best = None
    for stride in range(1, int(robot.column("n_frames").max()) + 2):
        a, _ = anchor_batches(robot, MineConfig(stages=("recall", "rank"), anchor_stride=stride))
        if best is None or abs(len(a) - anchors) < abs(len(best[1]) - anchors):
            best = (stride, a)
        if len(a) < anchors:
            break  # counts only fall from here (roughly), and we are past the target
    return best


def _cpu() -> float:
    import resource

    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def _time(fn) -> tuple[float, object]:
    """Wall seconds of ``fn()`` and its result; ``_time.cpu`` is then its CPU seconds (all
    threads and child processes): on a loaded, shared machine wall time also counts the waits
    for a core, CPU time does not."""
    c, t = _cpu(), time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t
    _time.cpu = _cpu() - c
    return wall, out


def time_cascade(robot_path: Path, pool_path: Path, out: Path, stride: int, language: bool,
                 rebuild: bool) -> tuple[float, dict]:
    """Wall seconds of one ``mine`` call (recall + rank) from the store paths, and its run."""
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig
    from simdex.pool import Pool

    n = Pool.open(pool_path).n_samples
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=stride,
                     recall=RecallConfig(recall_k=min(1000, n), use_language=language))
    shutil.rmtree(out, ignore_errors=True)
    return _time(lambda: mine(robot_path, pool_path, out, cfg, rebuild_index=rebuild))


def time_peer(fn, robot_path: Path, pool_path: Path, stride: int, limit: int | None = None,
              **kw) -> tuple[float, int]:
    """Wall seconds of one peer search from the store paths, over the first ``limit`` anchors
    (all by default); returns (seconds, anchors searched)."""
    from simdex.cascade.mine import MineConfig, anchor_batches
    from simdex.pool import Pool
    from simdex.robot import RobotStore

    def call():
        robot, pool = RobotStore.open(robot_path), Pool.open(pool_path)
        a, _ = anchor_batches(robot, MineConfig(stages=("recall", "rank"), anchor_stride=stride))
        a = a[:limit]
        fn(robot, a, pool, **kw)
        return len(a)

    return _time(call)


def dtw_block(pool) -> int:
    """Anchors per STRAP block that keep its cost tensor under :data:`DTW_CELLS` (results do
    not depend on it)."""
    from simdex.layout import WINDOW

    n = pool.column("n_frames")
    cells = WINDOW * int((n >= WINDOW).sum()) * int(n.max())
    return max(1, min(8, DTW_CELLS // max(cells, 1)))


def bench_crossover(work: Path, sizes: list[int], anchors: int, robot=None,
                    dtw_anchors: int | None = None, dtw_subset_from: int = 1_000_000,
                    data: Path | None = None, workers: int = 2) -> dict:
    """Time the cascade and both peers at every pool size; returns the figures.

    ``robot``: the anchors' robot store (default: G1 imported into ``work/robot``);
    ``dtw_anchors``: at pools of ``dtw_subset_from`` samples or more, DTW on only the first
    this many anchors; its time is then its per-pool part (timed alone, with no anchor) plus
    the rest scaled per anchor.
    """
    from simdex.bench.peers import exhaustive_search, strap_search
    from simdex.synth import SynthConfig, synth_pool

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    robot = robot or g1_robot(work, Path(data or DOC.parents[1] / "data"
                                         / "g1_inspire_pick_bottle"))
    stride, a = pick_stride(robot, anchors)
    pools = {}
    for n in sizes:
        t = time.perf_counter()
        pool = synth_pool(work / f"pool-{n}", n, SynthConfig(seed=0), workers=workers)
        pools[n] = (pool, time.perf_counter() - t)
    # one untimed cascade call first, so no timed call pays for importing faiss, pyarrow, ...
    time_cascade(robot.path, pools[min(sizes)][0].path, work / "warm-up", stride, True, False)
    rows = []
    for n in sizes:
        pool, gen_s = pools[n]
        times, cpu, runs = {}, {}, {}
        for i, (name, lang, rebuild) in enumerate(CASCADE):
            times[name], runs[name] = time_cascade(robot.path, pool.path,
                                                   work / f"runs-{n}" / f"cascade-{i}", stride,
                                                   lang, rebuild)
            cpu[name] = _time.cpu
        times[EXHAUSTIVE], _ = time_peer(exhaustive_search, robot.path, pool.path, stride)
        cpu[EXHAUSTIVE] = _time.cpu
        block = dtw_block(pool)
        s, done = time_peer(strap_search, robot.path, pool.path, stride,
                            dtw_anchors if n >= dtw_subset_from else None, block=block)
        c, fixed, fixed_c = _time.cpu, 0.0, 0.0
        if done < len(a):  # the per-pool part (opening, frame features) once, the rest per anchor
            fixed, _ = time_peer(strap_search, robot.path, pool.path, stride, 0, block=block)
            fixed_c = _time.cpu
            s = fixed + max(s - fixed, 0.0) * len(a) / done
            c = fixed_c + max(c - fixed_c, 0.0) * len(a) / done
        times[DTW], cpu[DTW] = s, c
        ref = times[REFERENCE]
        for name, s in times.items():
            r = runs.get(name)
            rows.append({"samples": n, "method": name, "wall_s": s, "ratio": s / ref,
                         "cpu_s": cpu[name], "cpu_ratio": cpu[name] / max(cpu[REFERENCE], 1e-9),
                         "measured_anchors": done if name == DTW else len(a),
                         "index_status": r.get("index_status") if r else "",
                         "dtw_fixed_s": fixed if name == DTW else None,
                         "stage_s": r.get("time_s") if r else None})
        rows[-len(times)]["pool_s"] = gen_s
    fastest = {}
    for n in sizes:
        mine_rows = [r for r in rows if r["samples"] == n]
        fastest[n] = min(mine_rows, key=lambda r: r["wall_s"])["method"]
    return {"rows": rows, "fastest": fastest, "anchors": int(len(a)), "stride": stride,
            "robot": str(robot.path), "robot_episodes": robot.n_episodes, "sizes": sizes,
            "load": os.getloadavg(), "cpus": os.cpu_count()}


def markdown(res: dict) -> str:
    """The ``crossover`` section of ``docs/benchmarks.md``."""
    sizes = res["sizes"]
    names = list(dict.fromkeys(r["method"] for r in res["rows"]))
    cell = {(r["samples"], r["method"]): r for r in res["rows"]}
    rows = []
    for m in names:
        row = {"method": m}
        for n in sizes:
            r = cell[(n, m)]
            row[f"{n:,} samples"] = f"{r['wall_s']:.2f} s ({r['ratio']:.2f}×)"
            row[f"{n:,} CPU"] = f"{r['cpu_s']:.2f} s ({r['cpu_ratio']:.2f}×)"
        rows.append(row)
    dtw = [cell[(n, DTW)] for n in sizes]
    scaled = [f"{r['samples']:,}" for r in dtw if r["measured_anchors"] < res["anchors"]]
    load = ", ".join(f"{v:.1f}" for v in res["load"])
    verdict = []
    for n in sizes:
        cas = min(cell[(n, c[0])]["wall_s"] for c in CASCADE[1::2])
        peer = min(cell[(n, EXHAUSTIVE)]["wall_s"], cell[(n, DTW)]["wall_s"])
        verdict.append(f"{n:,}: fastest {res['fastest'][n]}; the cascade with its index loaded "
                       f"is {peer / cas:.1f}× faster than the faster peer"
                       if cas < peer else
                       f"{n:,}: fastest {res['fastest'][n]}; the cascade is NOT faster than "
                       f"the faster peer ({cas:.2f} s vs {peer:.2f} s)")
    body = [
        "## Cascade against the peers by pool size (`simdex bench crossover`)",
        "",
        f"Wall seconds of one call each, from the store paths, {res['anchors']} anchors (real "
        f"G1 + Inspire demonstrations, `data/g1_inspire_pick_bottle`, {res['robot_episodes']} "
        f"episodes, one anchor every {res['stride']} frames, idle ones left out), on synthetic "
        "pools (`synth_pool(…, SynthConfig(seed=0))`) of each size, all measured in this one "
        "run. The cascade is Stage I recall (k = min(1000, pool)) + Stage II rank, writing its "
        "run files; first run = pose index built and persisted (`rebuild_index`), second run = "
        "loaded from `<pool>/indexes`. In parentheses: the time over the pose-only cascade's "
        "second run. The peers are `simdex.bench.peers` (same features, numpy, all anchors"
        + (f"; DTW at {', '.join(scaled)} samples on the first "
           f"{dtw[-1]['measured_anchors']} anchors: its per-pool part timed alone, "
           "with no anchor, plus the rest scaled per anchor" if scaled else "")
        + f"). Load average at the end (1/5/15 min): {load} on {res['cpus']} cores — the "
        "machine is shared with other jobs and heavily loaded, so absolute times are inflated "
        "and noisy; the ratios within a column were measured minutes apart.",
        "",
        "Wall time (the ratio to the reference in parentheses):",
        "",
        table(rows, ["method"] + [f"{n:,} samples" for n in sizes]),
        "",
        "CPU time of the same calls (all threads; not inflated by waiting for a core, so the "
        "steadier comparison on this loaded machine):",
        "",
        table(rows, ["method"] + [f"{n:,} CPU" for n in sizes]),
        "",
        *[f"- {v}" for v in verdict],
    ]
    return "\n".join(body)


def _run(args) -> int:
    import json

    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    res = bench_crossover(Path(args.work), sizes, args.anchors, dtw_anchors=args.dtw_anchors,
                          dtw_subset_from=args.dtw_subset_from, data=Path(args.data),
                          workers=args.workers)
    atomic_write_bytes(Path(args.work) / "results.json",
                       json.dumps(res, indent=1, default=str).encode())
    body = markdown(res)
    print(body)
    if not args.no_write:
        print(f"written to {write_section('crossover', body)}")
    return 0
