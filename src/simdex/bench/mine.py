"""``simdex bench mine``: the cascade at the paper's scale on one machine.

Targets (issue 4, this 2-core, 24 GiB machine): for a 32M-sample pool and 135K anchors,
Stage I + II in ≤ 15 minutes with peak memory ≤ 16 GiB; Stage I recall ≥ 0.95 of exact
search's candidates; on a subsample, the cascade's per-anchor top 10 overlapping ≥ 0.9 with an
exhaustive Stage II ranking of every pool sample, and the speed ratio between the two.

The pool is synthetic (``simdex.synth.synth_pool``). The anchors are the samples, every 10th
frame, of a second synthetic store of 1.35M frames (another seed, marked as robot data by the
benchmark only): Stage I and II read only the shared action, which robot and human stores hold
in the same form, so this measures the same work as 1.35M real robot frames would.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from simdex.bench import table, write_section

READING = (
    "Reading. Stage I search is the largest cost: `pose_topk` re-scores each FAISS list "
    "exactly so that sharded and one-index runs agree, and recall_k = 1000 pose neighbours are "
    "fetched per anchor. IVF recall against exhaustive exact search saturates slowly with "
    "nprobe (see the nprobe sweep): the 1000 nearest initial fingertip states of a dense pool "
    "spread over many Voronoi cells, so >= 0.95 needs hundreds of probed lists, beyond this "
    "machine's 15-minute budget. The top-10 agreement with an exhaustive Stage II ranking is "
    "low for two reasons measured on a 100K-sample pool: only about half of the exhaustive "
    "top 10 are among the 1000 pose-recalled candidates (the initial fingertip state predicts "
    "the future motion only in part), and the paper's rank-sum fusion depends on the candidate "
    "set (the same sample ranks differently among 1000 candidates than among the whole pool).")


def register(sub) -> None:
    p = sub.add_parser("mine", help="Stage I + II at scale; recall and exhaustive agreement")
    p.add_argument("--samples", type=int, default=32_034_551, help="pool samples")
    p.add_argument("--anchor-frames", type=int, default=1_350_000,
                   help="frames of the anchor store (anchors = frames / stride)")
    p.add_argument("--stride", type=int, default=10)
    p.add_argument("--recall-k", type=int, default=1000)
    p.add_argument("--nprobe", type=int, default=32)
    p.add_argument("--exact-queries", type=int, default=500,
                   help="anchors whose IVF candidates are checked against exact search")
    p.add_argument("--sub-samples", type=int, default=500_000,
                   help="pool size of the side-by-side exhaustive comparison")
    p.add_argument("--sub-anchors", type=int, default=100)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="ray: mine with the pool in shards held by Ray actors")
    p.add_argument("--address", default=None, help="Ray cluster (default: start one here)")
    p.add_argument("--shards", type=int, default=2, help="pool shards for --engine ray")
    p.add_argument("--work", default="out/bench/mine")
    p.add_argument("--nprobe-sweep", default=None, metavar="N,N,...",
                   help="only measure Stage I recall vs exact search and search time per nprobe")
    p.add_argument("--no-write", action="store_true")
    p.set_defaults(func=_run)


def _stores(work: Path, samples: int, anchor_frames: int, workers: int | None):
    from simdex.store import Store
    from simdex.synth import SynthConfig, synth_pool

    t = time.perf_counter()
    pool = synth_pool(work / "pool", samples, SynthConfig(seed=0), workers=workers)
    build_s = time.perf_counter() - t
    anchors = synth_pool(work / "anchors", max(anchor_frames - 30, 1), SynthConfig(seed=1),
                         workers=workers)
    return pool, Store.open(anchors.path), build_s


def _exact_topk(pool, indexed: np.ndarray, q: np.ndarray, k: int) -> np.ndarray:
    """Exact top-k sample ids ``(a, k)`` by (float64 inner product desc, sample id), in blocks.

    A float32 reference would not do: in a 32M-sample pool the scores around rank 1000 are
    closer together than float32 rounding, so a float32 "exact" list differs from the exact
    one by near-ties alone.
    """
    import faiss

    from simdex.recall import pose_descriptors, pose_topk

    block = 1 << 22
    ids, sc = [], []
    for i in range(0, len(indexed), block):
        flat = faiss.IndexFlatIP(30)
        flat.add(pose_descriptors(pool, indexed[i:i + block]))
        got, score = pose_topk(flat, indexed[i:i + block], pool, q, k)
        ids.append(got)
        sc.append(score)
    ids, sc = np.concatenate(ids, axis=1), np.concatenate(sc, axis=1)
    out = np.empty((len(q), k), np.int64)
    for j in range(len(q)):
        out[j] = ids[j][np.lexsort((ids[j], -sc[j]))[:k]]
    return out


def nprobe_sweep(pool, robot, cfg, nprobes: list[int], n_queries: int) -> list[dict]:
    """Stage I pose recall against exact search, and FAISS search time, per ``nprobe``."""
    from simdex.mine import anchor_samples
    from simdex.recall import Recall, pose_descriptors, pose_topk

    rec = Recall(cfg).build(pool)
    a = anchor_samples(robot, 10)
    a = a[np.linspace(0, len(a) - 1, min(n_queries, len(a))).astype(int)]
    q = pose_descriptors(robot, a)
    k = cfg.pose_k or cfg.recall_k
    exact = _exact_topk(pool, rec.indexed, q, k)
    rows = []
    for nprobe in nprobes:
        rec.index.nprobe = nprobe
        t = time.perf_counter()
        got, _ = pose_topk(rec.index, rec.indexed, pool, q, k)
        ms = (time.perf_counter() - t) / len(q) * 1e3
        hit = np.mean([len(np.intersect1d(g, e)) / k for g, e in zip(got, exact, strict=True)])
        rows.append({"nprobe": nprobe, "recall vs exact": float(hit),
                     "pose search ms/anchor": ms})
    return rows


def recall_vs_exact(pool, robot, cfg, n_queries: int) -> float:
    """Share of exact search's pose top-k that the configured (IVF) index also returns."""
    if len(pool.sample_valid) <= cfg.exact_max:
        return 1.0  # searched exactly
    rows = nprobe_sweep(pool, robot, cfg, [cfg.nprobe], n_queries)
    return rows[0]["recall vs exact"]


def exhaustive_top(pool, robot, anchors: np.ndarray, keep: int, block: int = 200_000):
    """What earlier retrieval tools do: Stage II against every pool sample, no index.

    Returns the deduplicated top ``keep`` sample ids per anchor and the wall time.
    """
    from simdex.ranking import (
        component_distances,
        dedup_by_episode,
        fused_ranks,
        motion_features,
        stage2_order,
    )

    t = time.perf_counter()
    A = motion_features(robot, anchors)
    ids = np.flatnonzero(np.asarray(pool.sample_valid) > 0)
    dist = np.zeros((len(anchors), 4, len(ids)), np.float32)
    for i in range(0, len(ids), block):
        C = motion_features(pool, ids[i:i + block])
        for j in range(len(anchors)):
            dist[j, :, i:i + block] = component_distances(A, j, C)
    tops = []
    for j in range(len(anchors)):
        _, rsum = fused_ranks(dist[j])
        order = stage2_order(rsum)
        tops.append(ids[dedup_by_episode(order, pool.sample_episode[ids], keep)])
    return tops, time.perf_counter() - t


def cascade_top(pool, robot, anchors: np.ndarray, cfg, keep: int):
    """The cascade's deduplicated Stage II top ``keep`` per anchor, and its wall time."""
    from simdex.ranking import (
        component_distances,
        dedup_by_episode,
        fused_ranks,
        motion_features,
        stage2_order,
    )
    from simdex.recall import Recall, pose_descriptors

    t = time.perf_counter()
    rec = Recall(cfg).build(pool)
    cand = rec.search(pose_descriptors(robot, anchors), robot.sample_instruction(anchors),
                      robot.embeddings)[0]
    A = motion_features(robot, anchors)
    tops = []
    for j in range(len(anchors)):
        c = cand[j][cand[j] >= 0]
        _, rsum = fused_ranks(component_distances(A, j, motion_features(pool, c)))
        tops.append(c[dedup_by_episode(stage2_order(rsum), pool.sample_episode[c], keep)])
    return tops, time.perf_counter() - t


def _run(args) -> int:
    from simdex.mine import MineConfig, anchor_samples, mine
    from simdex.recall import RecallConfig
    from simdex.store import Store
    from simdex.synth import SynthConfig, synth_pool

    work = Path(args.work)
    pool, robot, build_s = _stores(work, args.samples, args.anchor_frames, args.workers)
    rcfg = RecallConfig(recall_k=args.recall_k, nprobe=args.nprobe)
    if args.nprobe_sweep:
        rows = nprobe_sweep(pool, robot, rcfg, [int(x) for x in args.nprobe_sweep.split(",")],
                            args.exact_queries)
        body = ("## Stage I recall against exact search, per nprobe (`simdex bench mine "
                "--nprobe-sweep`)\n\n"
                f"{pool.n_samples:,}-sample synthetic pool, IVF index as `simdex mine` builds it, "
                f"{args.exact_queries} anchors, top {rcfg.pose_k or rcfg.recall_k}. Both lists "
                "are ranked by exact float64 score then sample id (`pose_topk`); the reference "
                "is an exhaustive flat search. Search time includes the exact re-scoring.\n\n"
                + table(rows))
        print(body)
        if not args.no_write:
            print(f"written to {write_section('mine-nprobe', body)}")
        return 0
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=args.stride, recall=rcfg,
                     batch=512)
    t = time.perf_counter()
    if args.engine == "ray":
        from simdex.mine_ray import mine_distributed

        run = mine_distributed(robot, pool, work / "run", cfg, address=args.address,
                               shards=args.shards)
    else:
        run = mine(robot, pool, work / "run", cfg)
    wall = time.perf_counter() - t
    st = run["time_s"]
    peak = max(run["peak_rss_bytes"].values())
    rec = recall_vs_exact(pool, robot, rcfg, args.exact_queries)

    sub = synth_pool(work / "sub", args.sub_samples, SynthConfig(seed=2), workers=args.workers)
    sub = Store.open(sub.path)
    a = anchor_samples(robot, args.stride)
    a = a[np.linspace(0, len(a) - 1, min(args.sub_anchors, len(a))).astype(int)]
    sub_cfg = RecallConfig(recall_k=args.recall_k, use_language=False)
    c_top, c_s = cascade_top(sub, robot, a, sub_cfg, 10)
    e_top, e_s = exhaustive_top(sub, robot, a, 10)
    overlap = float(np.mean([len(np.intersect1d(c, e)) / 10 for c, e in
                             zip(c_top, e_top, strict=True)]))
    rows = [
        {"measure": "pool / anchors", "value": f"{pool.n_samples:,} samples "
         f"({pool.n_episodes:,} episodes) / {run['counts']['anchors']:,} anchors",
         "target": "32,034,551 / 135,000", "met": ""},
        {"measure": "engine / Stage I index", "value": f"{args.engine} / {run['recall_index']}",
         "target": "", "met": ""},
        {"measure": "Stage I time (index build + search)",
         "value": f"{st.get('index', 0) + st.get('recall', 0):,.0f} s "
                  f"(build {st.get('index', 0):,.0f} s)", "target": "", "met": ""},
        {"measure": "Stage II time", "value": f"{st.get('rank', 0):,.0f} s", "target": "",
         "met": ""},
        {"measure": "Stage I + II wall time (whole `mine` call)", "value": f"{wall:,.0f} s",
         "target": "≤ 900 s", "met": "yes" if wall <= 900 else "no"},
        {"measure": "peak memory (resident)", "value": f"{peak / 2**30:.2f} GiB",
         "target": "≤ 16 GiB", "met": "yes" if peak <= 16 * 2**30 else "no"},
        {"measure": f"Stage I recall vs exact search ({args.exact_queries} anchors, "
                    f"top {rcfg.recall_k})", "value": f"{rec:.3f}", "target": "≥ 0.95",
         "met": "yes" if rec >= 0.95 else "no"},
        {"measure": f"top-10 overlap, cascade vs exhaustive ({len(a)} anchors, "
                    f"{sub.n_samples:,}-sample pool, pose-only recall)",
         "value": f"{overlap:.3f}", "target": "≥ 0.9", "met": "yes" if overlap >= 0.9 else "no"},
        {"measure": "cascade vs exhaustive wall time (same subsample)",
         "value": f"{c_s:.1f} s vs {e_s:.1f} s: {e_s / c_s:.1f}× faster", "target": "",
         "met": ""},
    ]
    body = ("## Mining at scale (`simdex bench mine`)\n\n"
            f"Synthetic pool built with `synth_pool` in {build_s:,.0f} s (or reused). Anchors: "
            "samples every 10th frame of a second synthetic store (see `simdex.bench.mine`). "
            f"Load average at the end: {os.getloadavg()[0]:.1f}.\n\n"
            + table(rows, ["measure", "value", "target", "met"]) + "\n\n" + READING)
    print(body)
    if not args.no_write:
        print(f"written to {write_section('mine', body)}")
    return 0
