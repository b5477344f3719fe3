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

from simdex.bench import table, utc_stamp, write_section
from simdex.io import atomic_write_json, read_json

READING = (
    "Reading. Stage I holds three pose indexes (`simdex.cascade.recall`): the bimanual samples "
    "in 30-D for bimanual anchors and one 15-D index per hand for one-hand anchors (one joint "
    "30-D index scattered the samples close in one hand over lists of every posture of the "
    "other). Each is IVF with sqrt(n)/2 lists, trained by FAISS k-means, and stores the pool's "
    "descriptors as float16 codes (`RecallConfig.codes`): half the memory of float32, with a "
    "rounding below that of the float16 positions they come from; the exact score is defined "
    "on the codes, so each anchor's list is still exact among its probed vectors and shards, "
    "threads and batch sizes give the same bytes. Each list is stored dimension-major, a "
    "(dim, n) block (`PoseIndex.packed`): OpenBLAS multiplies the few anchors that probe a "
    "list with such a block without repacking it, where it repacked the row-major transpose "
    "on every call (Stage I 1.9-2.5 against 2.5-3.1 ms per anchor, one process, side by "
    "side, the same lists); the product runs in numpy's BLAS or torch's, whichever this "
    "machine runs faster, timed once per process (`pose_index.scan_product`; the survivors "
    "are re-scored exactly, so the bytes are the same with either: on the Xeon of "
    "2026-12-21 torch's, Stage I 2.5-2.7 against 2.9-3.3 ms per anchor, one process, the "
    "same lists). Stage II's component distances are one compiled pass (numba) "
    "over each candidate's feature row, where numpy made four (a gathered copy, the "
    "difference, the square, the segment sums): Stage II 1.05-1.3 against 1.8-2.1 ms per "
    "anchor, one process, the same table. The indexes are built once, in two passes "
    "(lists, then vectors scattered into memory-mapped files, so the vectors are never held "
    "twice; the first pass keeps the descriptors in a scratch file that the second reads "
    "back in order, where it gathered them from the pool again: 151-166 against 187 s), "
    "written beside the pool under a key of the pool's checksum and the index "
    "settings (`simdex.cascade.index_cache`), and memory-mapped by every later run after a "
    "size and probe-checksum check. Each batch of anchors is cut into runs of 1,024 "
    "consecutive anchors, handed to whichever of the worker processes (one per core, one "
    "BLAS and one torch thread each) is free, every batch queued at once. Threads in one "
    "process serialise on the GIL, since a list scan and a Stage II gather are many small "
    "numpy calls (the threads row below; with Stage II's distances compiled, which run "
    "without the GIL, the gap narrowed from 1.20x to 1.07-1.30x in three runs today); one "
    "run per worker and batch left a worker idle "
    "while the other finished a costlier run (2.54-2.88 against 2.32-2.44 ms per anchor "
    "with runs of 1,024, same session). A run is searched in sub-runs of 512; a sub-run "
    "scans each list it probes once, for all of its anchors that probe it (consecutive "
    "anchors probe nearly the same lists): each anchor's nearest list first, which sets its "
    "threshold, then every other probed list in one pass (rounds of growing size, with the "
    "thresholds raised between them, scanned a list up to once per round: Stage I 2.05 "
    "against 2.35 ms per anchor, one thread, alternated in one process, the same lists), "
    "and Stage II fuses, ranks and deduplicates a "
    "block of anchors at once with row-wise sorts. The workers memory-map the same index "
    "and pool, so those pages are held once, and the runs they return make the bytes one "
    "process writes. The first run's batches also pay for the first reads of the index it has just "
    "written; the second run, on the same anchors with the index loaded, is what every batch "
    "after the first costs in a long run (its projection is information; the target row "
    "keeps the first run's). "
    "The top-10 agreement with an exhaustive Stage II ranking "
    "(information rows) is a property of the paper's Stage I, not of the index: the "
    "exhaustive top 10 sit far down the initial-posture order, so a recall by posture cannot "
    "hand them over; that target is retired (issue 18) for fidelity to the method, the "
    "cascade with IVF Stage I against the same cascade with exact Stage I.")


PAPER_SAMPLES = 32_034_551
"""The paper's pool; a pool of another size (all of EgoDex's, ~90M) has its own targets."""


def register(sub) -> None:
    p = sub.add_parser("mine", help="Stage I + II at scale; recall and exhaustive agreement")
    p.add_argument("--samples", type=int, default=PAPER_SAMPLES, help="pool samples")
    p.add_argument("--anchor-frames", type=int, default=1_350_000,
                   help="frames of the anchor store (anchors = frames / stride)")
    p.add_argument("--stride", type=int, default=1, help="anchor stride in robot frames")
    p.add_argument("--sub-anchor-frames", type=int, default=135_000,
                   help="frames of the anchor store the measured run mines (its time per "
                        "anchor is projected to --anchor-frames; 0: mine the whole store)")
    p.add_argument("--overlap-anchors", type=int, default=200,
                   help="anchors of the IVF-vs-exact Stage I cascade comparison")
    p.add_argument("--recall-k", type=int, default=1000,
                   help="Stage I candidates kept per anchor after fusion")
    p.add_argument("--nprobe", type=int, default=32, help="IVF lists visited per query")
    p.add_argument("--exact-queries", type=int, default=500,
                   help="anchors whose IVF candidates are checked against exact search")
    p.add_argument("--sub-samples", type=int, default=500_000,
                   help="pool size of the side-by-side exhaustive comparison")
    p.add_argument("--sub-anchors", type=int, default=100,
                   help="anchors used for the recall measurement against exact search")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: all cores)")
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="ray: mine with the pool in shards held by Ray actors")
    p.add_argument("--address", default=None, help="Ray cluster (default: start one here)")
    p.add_argument("--shards", type=int, default=2, help="pool shards for --engine ray")
    p.add_argument("--work", default="out/bench/mine",
                   help="working directory for inputs, runs and results (reused when present)")
    p.add_argument("--batch", type=int, default=4096,
                   help="anchors per batch of the measured run (Stage I scans each list once "
                        "per batch; default 4096)")
    p.add_argument("--memory-limit", type=float, default=None, metavar="GIB",
                   help="first run the measured mine in a fresh process in a memory cgroup "
                        "capped at GIB (anonymous memory and page cache together; "
                        "simdex.bench.memlimit), after dropping the page cache")
    p.add_argument("--nprobe-sweep", default=None, metavar="N,N,...",
                   help="only measure Stage I recall vs exact search and search time per nprobe")
    p.add_argument("--peers", type=int, default=0, metavar="N",
                   help="only time Stage I (both survivor passes) beside FAISS IndexIVFFlat "
                        "and IndexIVFScalarQuantizer fp16 on the same lists, for N bimanual "
                        "anchors, with recall vs exact search (simdex.bench.mine_peers)")
    p.add_argument("--full", action="store_true",
                   help="mine every moving sample of the anchor store (--anchor-frames, "
                        "--stride) in a fresh process, inside --memory-limit if given; "
                        "resumable; no projection (simdex.bench.mine_full)")
    p.add_argument("--build-only", action="store_true",
                   help="only build (or resume) the pool and anchor store, recording the "
                        "pool's build time for a later --full run's section")
    p.add_argument("--release-pages", action="store_true",
                   help="with --full: unmap Stage II's pool pages after every batch "
                        "(simdex.cascade.pages), in a run directory and section of its own")
    p.add_argument("--no-write", action="store_true",
                   help="print the section, do not touch docs/benchmarks.md")
    p.set_defaults(func=_run)


BUILD_RECORD = "pool_build.json"
"""Beside the pool in the work directory (not in it: a store's bytes are its data's only)."""


def pool_build(work: Path) -> dict | None:
    """The record of the call that built ``work/pool`` from nothing in one go (its time, rate,
    workers, date), or None: never recorded, or the build was resumed after a kill (its time
    is then not one build's)."""
    f = Path(work) / BUILD_RECORD
    if not f.exists():
        return None
    rec = read_json(f)
    return None if rec.get("resumed", True) else rec


def _stores(work: Path, samples: int, anchor_frames: int, workers: int | None):
    """The synthetic pool and anchor store, built or resumed or reused; ``build_s`` is the
    pool's build time when one uninterrupted call built it (this one or an earlier one,
    :func:`pool_build`), else this call's time (0 when reused)."""
    from simdex.outdir import staging_dir
    from simdex.store import Store
    from simdex.synth import SynthConfig, synth_pool

    out = work / "pool"

    def stamp() -> int | None:  # the manifest is written last, when a build ends
        m = out / "manifest.json"
        return m.stat().st_mtime_ns if m.exists() else None

    before = stamp()
    fresh = before is None and not staging_dir(out).exists()
    rec_file = work / BUILD_RECORD
    t = time.perf_counter()
    pool = synth_pool(out, samples, SynthConfig(seed=0), workers=workers)
    build_s = time.perf_counter() - t
    if stamp() != before or not rec_file.exists():  # built now, or never recorded
        work.mkdir(parents=True, exist_ok=True)
        atomic_write_json(rec_file, {
            "samples": pool.n_samples, "build_s": build_s, "resumed": not fresh,
            "workers": workers or os.cpu_count(), "load_avg": os.getloadavg()[0],
            "date": utc_stamp()})
    rec = pool_build(work)
    if rec is not None and rec["samples"] == pool.n_samples:
        build_s = float(rec["build_s"])
    anchors = synth_pool(work / "anchors", max(anchor_frames - 30, 1), SynthConfig(seed=1),
                         workers=workers)
    return pool, Store.open(anchors.path), build_s


def _exact_topk(pool, indexed: np.ndarray, q: np.ndarray, k: int, block: int = 1 << 22,
                codes: str = "float16") -> np.ndarray:
    """Exact top-k sample ids ``(a, k)`` by (float64 pose score desc, sample id), no IVF,
    over the descriptors stored as ``codes`` (``RecallConfig.codes``).

    An independent reference: FAISS's exhaustive float32 search (``IndexFlatIP``) proposes
    each block's list, which is re-scored exactly and lengthened until no vector it left out
    could still enter the top k. A float32 list alone would not do: in a 32M-sample pool the
    scores around rank 1000 are closer together than float32 rounding.
    """
    import faiss

    from simdex.cascade.mine_ray import merge_topk
    from simdex.cascade.pose_index import SCORE_EPS, exact_scores
    from simdex.cascade.recall import PARTS, pose_descriptors, query_hands

    sv = np.asarray(pool.sample_valid)[indexed]
    hands = query_hands(q)
    out = np.full((len(q), k), -1, np.int64)
    for _, bits, cols in PARTS:
        rows = np.flatnonzero(hands == bits)
        if not len(rows):
            continue
        qq = np.ascontiguousarray(q[rows][:, cols])
        members = indexed[(sv & bits) == bits]
        parts = []
        for i in range(0, len(members), block):
            ids = members[i:i + block]
            desc = pose_descriptors(pool, ids)[:, cols].astype(codes)
            flat = faiss.IndexFlatIP(desc.shape[1])
            flat.add(np.asarray(desc, np.float32))
            got = np.full((len(rows), k), -1, np.int64)
            score = np.full((len(rows), k), -np.inf)
            todo, kk = np.arange(len(rows)), min(len(ids), k + 256)
            while len(todo):
                D, I = flat.search(qq[todo], kk)
                again = []
                for j, r in enumerate(todo):
                    ex = exact_scores(desc[I[j]], qq[r])
                    top = np.lexsort((ids[I[j]], -ex))[:k]
                    got[r, :len(top)], score[r, :len(top)] = ids[I[j]][top], ex[top]
                    if kk < len(ids) and ex[top[-1]] <= D[j, -1] + SCORE_EPS:
                        again.append(r)
                todo, kk = np.asarray(again, np.int64), min(len(ids), 2 * kk)
            parts.append((got, score))
        out[rows] = merge_topk(parts, k)
    return out


def nprobe_sweep(pool, robot, cfg, nprobes: list[int], n_queries: int) -> list[dict]:
    """Stage I pose recall against exact search, and search time, per ``nprobe``.

    Recall is reported for all sampled anchors and for the bimanual and one-hand ones apart;
    the time is per anchor over a batch of the run's size (4,096 anchors).
    """
    from simdex.cascade.mine import anchor_samples
    from simdex.cascade.recall import Recall, pose_descriptors, pose_search, query_hands

    rec = Recall(cfg).build(pool)
    a_all = anchor_samples(robot, 10)
    a = a_all[np.linspace(0, len(a_all) - 1, min(n_queries, len(a_all))).astype(int)]
    q = pose_descriptors(robot, a)
    hands = query_hands(q)
    k = cfg.pose_k or cfg.recall_k
    exact = _exact_topk(pool, rec.indexed, q, k, codes=cfg.codes)
    batch = pose_descriptors(robot, a_all[np.linspace(0, len(a_all) - 1, 4096).astype(int)])
    rows = []
    for nprobe in nprobes:
        got, _ = pose_search(rec.indexes, q, k, nprobe)
        hit = np.array([len(np.intersect1d(g, e)) / k for g, e in zip(got, exact, strict=True)])
        t = time.perf_counter()
        pose_search(rec.indexes, batch, k, nprobe)
        ms = (time.perf_counter() - t) / len(batch) * 1e3
        rows.append({"nprobe": nprobe, "recall vs exact": round(float(hit.mean()), 4),
                     "bimanual": round(float(hit[hands == 3].mean()), 4),
                     "one hand": round(float(hit[hands != 3].mean()), 4),
                     "pose search ms/anchor": round(ms, 3)})
    return rows


def faiss_baseline(pool, robot, cfg, nprobe: int, n: int = 2048) -> dict:
    """FAISS's own IVF scan (``IndexIVFFlat``, one scan per query) over the bimanual index's
    lists, for the same anchors: what :mod:`simdex.cascade.pose_index` replaces."""
    import faiss

    from simdex.cascade.mine import anchor_samples
    from simdex.cascade.recall import PARTS, pose_descriptors, query_hands, train_pose_indexes

    indexed = np.flatnonzero(np.asarray(pool.sample_valid) > 0).astype(np.int64)
    cent = train_pose_indexes(pool, indexed, cfg)["both"]
    if cent is None:
        return {}
    _, bits, cols = PARTS[0]
    quant = faiss.IndexFlatL2(30)
    quant.add(cent)
    index = faiss.IndexIVFFlat(quant, 30, len(cent), faiss.METRIC_INNER_PRODUCT)
    index.is_trained = True
    members = indexed[(np.asarray(pool.sample_valid)[indexed] & bits) == bits]
    for i in range(0, len(members), 1 << 20):
        index.add(pose_descriptors(pool, members[i:i + (1 << 20)]))
    index.nprobe = nprobe
    a = anchor_samples(robot, 10)
    q = pose_descriptors(robot, a)
    q = q[query_hands(q) == bits][:n]
    t = time.perf_counter()
    index.search(q, cfg.pose_k or cfg.recall_k)
    return {"nprobe": nprobe, "faiss ms/anchor": round((time.perf_counter() - t) / len(q) * 1e3,
                                                       3)}


def recall_vs_exact(pool, robot, cfg, n_queries: int) -> float:
    """Share of exact search's pose top-k that the configured (IVF) indexes also return."""
    rows = nprobe_sweep(pool, robot, cfg, [cfg.nprobe], n_queries)
    return rows[0]["recall vs exact"]


def _stage2_top(pool, ids: np.ndarray, dist: np.ndarray, keep: int) -> np.ndarray:
    """The deduplicated Stage II top ``keep`` of samples ``ids (k,)`` by their component
    distances ``dist (4, k)`` (ids in that order break ties), as :mod:`simdex.cascade.mine`
    ranks."""
    from simdex.cascade.ranking import dedup_by_episode, fused_ranks, stage2_order

    order = stage2_order(fused_ranks(dist)[1])
    return ids[dedup_by_episode(order, pool.sample_episode[ids], keep)]


def exhaustive_top(pool, robot, anchors: np.ndarray, keep: int, block: int = 200_000,
                   motion_k: tuple[int, ...] = ()):
    """What earlier retrieval tools do: Stage II against every pool sample, no index.

    Returns the deduplicated top ``keep`` sample ids per anchor and the wall time; with
    ``motion_k``, also (outside the timing) the share of those top ``keep`` found among each
    anchor's ``k`` nearest samples by a motion distance: the sum of the four component
    distances, each divided by its median over all (anchor, sample) pairs.
    """
    from simdex.cascade.ranking import component_distances, motion_features

    t = time.perf_counter()
    A = motion_features(robot, anchors)
    ids = np.flatnonzero(np.asarray(pool.sample_valid) > 0)
    dist = np.zeros((len(anchors), 4, len(ids)), np.float32)
    for i in range(0, len(ids), block):
        C = motion_features(pool, ids[i:i + block])
        for j in range(len(anchors)):
            dist[j, :, i:i + block] = component_distances(A, j, C)
    tops = [_stage2_top(pool, ids, dist[j], keep) for j in range(len(anchors))]
    wall = time.perf_counter() - t
    if not motion_k:
        return tops, wall
    scale = np.array([np.median(c[np.isfinite(c)]) for c in dist.transpose(1, 0, 2)])
    motion = (dist / scale[None, :, None]).sum(axis=1)   # (anchors, samples), inf: a hand lacks

    def nearest(j: int, k: int) -> np.ndarray:
        return np.argpartition(motion[j], k)[:k] if k < len(ids) else np.arange(len(ids))

    found = {k: float(np.mean([np.isin(np.searchsorted(ids, top), nearest(j, k))
                               for j, top in enumerate(tops)])) for k in motion_k}
    return tops, wall, found


def pose_ranks(pool, robot, anchors: np.ndarray, samples: list[np.ndarray],
               codes: str = "float16") -> np.ndarray:
    """Exact Stage I pose rank (1 = nearest, among the samples with the anchor's hands) of
    each anchor's ``samples`` (descriptors stored as ``codes``); returns them all,
    concatenated."""
    from simdex.cascade.pose_index import exact_scores
    from simdex.cascade.recall import pose_descriptors, query_hands

    ids = np.flatnonzero(np.asarray(pool.sample_valid) > 0).astype(np.int64)
    have = np.asarray(pool.sample_valid)[ids]
    desc = pose_descriptors(pool, ids).astype(codes)
    q = pose_descriptors(robot, anchors)
    out = []
    for j, h in enumerate(query_hands(q)):
        m = (have & h) == h
        sc, mid = exact_scores(desc[m], q[j]), ids[m]
        for s in samples[j]:
            mine = sc[np.searchsorted(mid, s)]
            out.append(1 + int(np.sum(sc > mine) + np.sum((sc == mine) & (mid < s))))
    return np.asarray(out)


def cascade_top(pool, robot, anchors: np.ndarray, cfg, keep: int):
    """The cascade's deduplicated Stage II top ``keep`` per anchor, and its wall time."""
    from simdex.cascade.ranking import motion_features
    from simdex.cascade.recall import Recall, pose_descriptors

    t = time.perf_counter()
    rec = Recall(cfg).build(pool)
    cand = rec.search(pose_descriptors(robot, anchors), robot.sample_instruction(anchors),
                      robot.embeddings)[0]
    tops = stage2_tops(pool, motion_features(robot, anchors), cand, keep)
    return tops, time.perf_counter() - t


def stage2_tops(pool, A, cand: np.ndarray, keep: int) -> list[np.ndarray]:
    """Per anchor, the deduplicated Stage II top ``keep`` of its candidates ``cand (a, K)``
    (−1 pads), ``A`` the anchors' motion features."""
    from simdex.cascade.ranking import component_distances, motion_features

    tops = []
    for j in range(len(cand)):
        c = cand[j][cand[j] >= 0]
        tops.append(_stage2_top(pool, c, component_distances(A, j, motion_features(pool, c)),
                                keep))
    return tops


def gemm_rate(seconds: float = 2.0) -> float:
    """This machine's float32 matrix-product rate (FLOP/s) on Stage I's shapes: a batch of
    queries (4096, 30) against a list chunk (30, 32768), all cores, in the product Stage I
    uses (:func:`simdex.cascade.pose_index.scan_product`)."""
    from simdex.cascade.pose_index import scan_product

    product = scan_product()
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4096, 30)).astype(np.float32)
    v = np.ascontiguousarray(rng.normal(size=(32768, 30)).astype(np.float32).T)
    product(q, v)
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        product(q, v)
        n += 1
    return n * 2 * 4096 * 30 * 32768 / (time.perf_counter() - t)


def probed_flops(indexes, queries: np.ndarray, nprobe: int) -> float:
    """FLOPs of scoring every vector of each query's probed lists once (the compute floor)."""
    from simdex.cascade.recall import PARTS, query_hands

    hands = query_hands(queries)
    total = 0.0
    for name, bits, cols in PARTS:
        rows = np.flatnonzero(hands == bits)
        if not len(rows):
            continue
        ix = indexes[name]
        sizes = np.diff(ix.offsets)
        probes = ix.probe(np.asarray(queries)[rows][:, cols], nprobe)
        total += float(sizes[probes].sum()) * 2 * ix.dim
    return total


def cascade_vs_exact_stage1(pool, robot, anchors: np.ndarray, rec, keep: int = 10) -> float:
    """Mean top-``keep`` overlap of the cascade (recall + rank) with its IVF Stage I against the
    same cascade with exact Stage I (FAISS exhaustive search re-scored exactly, fused with the
    same language list, ranked by the same Stage II)."""
    from simdex.cascade.ranking import motion_features
    from simdex.cascade.recall import pose_descriptors, pose_search

    cfg = rec.config
    k = cfg.pose_k or cfg.recall_k
    q = pose_descriptors(robot, anchors, fingers=rec.fingers)
    instr, emb = robot.sample_instruction(anchors), robot.embeddings
    lists = {"ivf": pose_search(rec.indexes, q, k, cfg.nprobe, rec.threads)[0],
             "exact": _exact_topk(pool, rec.indexed, q, k, codes=cfg.codes)}
    A = motion_features(robot, anchors)
    tops = {name: stage2_tops(pool, A, rec.fuse(pose_ids, instr, emb)[0], keep)
            for name, pose_ids in lists.items()}
    return float(np.mean([len(np.intersect1d(a, b)) / max(1, len(b)) for a, b in
                          zip(tops["ivf"], tops["exact"], strict=True)]))


def limited_run(gib: float, robot, pool, out: Path, cfg, ix_dir: Path,
                drop_system_cache: bool = True):
    """The measured run in a fresh process inside a ``gib`` GiB memory cgroup, after the page
    cache is dropped, so every page it reads is charged to it (:mod:`simdex.bench.memlimit`).

    Returns its ``run.json`` (None if it failed, e.g. killed for memory) and the
    :class:`~simdex.bench.memlimit.MemoryLimit` with the cgroup's figures.
    """
    import json
    import subprocess
    import sys

    from simdex.bench.memlimit import MemoryLimit

    job = {"robot": str(robot.path), "pool": str(pool.path), "out": str(out),
           "index_dir": str(ix_dir), "stride": cfg.anchor_stride, "batch": cfg.batch,
           "recall_k": cfg.recall.recall_k, "nprobe": cfg.recall.nprobe}
    with MemoryLimit(int(gib * 2**30), evict=[pool.path, ix_dir],
                     drop_system_cache=drop_system_cache) as lim:
        done = subprocess.run([sys.executable, "-c", "from simdex.bench.mine import "
                               "limited_child; limited_child()", json.dumps(job)])
    return (read_json(out / "run.json") if done.returncode == 0 else None), lim


def limited_child() -> None:
    """The process :func:`limited_run` starts: one ``mine`` call, its settings as JSON in
    ``argv[1]``."""
    import json
    import sys

    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.recall import RecallConfig
    from simdex.store import Store

    job = json.loads(sys.argv[1])
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=job["stride"], batch=job["batch"],
                     recall=RecallConfig(recall_k=job["recall_k"], nprobe=job["nprobe"]))
    # opened as plain stores, as the benchmark does: its anchors are a synthetic pool's samples
    mine(Store.open(job["robot"]), Store.open(job["pool"]), job["out"], cfg,
         index_dir=job["index_dir"], rebuild_index=True, overwrite=True)


def _run(args) -> int:
    from simdex.cascade.mine import MineConfig, anchor_samples, mine, pool_include
    from simdex.cascade.recall import Recall, RecallConfig
    from simdex.store import Store
    from simdex.synth import SynthConfig, synth_pool

    if args.full:  # its room is checked before the stores are built
        from simdex.bench.mine_full import run_full

        return run_full(args)
    work = Path(args.work)
    pool, robot, build_s = _stores(work, args.samples, args.anchor_frames, args.workers)
    if args.build_only:  # the stores for a later --full (a 90M pool takes over an hour)
        from simdex.bench.mine_full import _tree_bytes

        rec = pool_build(work)
        print(f"{pool.path}: {pool.n_samples:,} samples, "
              f"{_tree_bytes(Path(pool.path)) / max(1, pool.n_samples):.1f} B per sample; "
              + (f"built in {rec['build_s']:,.0f} s ({pool.n_samples / rec['build_s']:,.0f} "
                 f"samples/s, {rec['workers']} workers, {rec['date']})" if rec else
                 f"this call {build_s:,.0f} s (resumed or reused: no build rate)")
              + f"; anchors {robot.path}: {robot.n_samples:,} samples")
        return 0
    rcfg = RecallConfig(recall_k=args.recall_k, nprobe=args.nprobe)
    if args.peers:
        from simdex.bench.mine_peers import run_peers

        body = run_peers(args, pool, robot, rcfg, work / "indexes")
        print(body)
        if not args.no_write:
            print(f"written to {write_section('mine-peers', body)}")
        return 0
    if args.nprobe_sweep:
        rows = nprobe_sweep(pool, robot, rcfg, [int(x) for x in args.nprobe_sweep.split(",")],
                            args.exact_queries)
        base = faiss_baseline(pool, robot, rcfg, rcfg.nprobe)
        body = ("## Stage I recall against exact search, per nprobe (`simdex bench mine "
                "--nprobe-sweep`)\n\n"
                f"{pool.n_samples:,}-sample synthetic pool, pose indexes as `simdex mine` builds "
                f"them, {args.exact_queries} anchors, top {rcfg.pose_k or rcfg.recall_k}. Both "
                "lists are ranked by exact float64 score then sample id; the reference is "
                "FAISS's exhaustive flat search, re-scored exactly (`_exact_topk`). Search time "
                "is per anchor over a batch of 4,096 anchors and includes the exact re-scoring."
                "\n\n" + table(rows))
        if base:
            body += ("\n\nFor comparison, FAISS's own IVF scan (`IndexIVFFlat`, the same "
                     f"centroids and lists, nprobe {base['nprobe']}) takes "
                     f"{base['faiss ms/anchor']} ms per bimanual anchor for the top "
                     f"{rcfg.pose_k or rcfg.recall_k}, without the exact re-scoring.")
        print(body)
        if not args.no_write:
            print(f"written to {write_section('mine-nprobe', body)}")
        return 0
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=args.stride, recall=rcfg,
                     batch=args.batch)
    ix_dir = work / "indexes"
    # the measured run: every frame of a part of the anchor store an anchor (stride 1)
    if args.sub_anchor_frames and args.engine == "local":
        robot_run = Store.open(synth_pool(work / f"anchors-{args.sub_anchor_frames}",
                                          max(args.sub_anchor_frames - 30, 1),
                                          SynthConfig(seed=1), workers=args.workers).path)
    else:
        robot_run = robot
    import shutil

    # measured runs start from nothing: a finished run of the same settings would be reused
    for old in ("run", "run2", "run-limited", "run-threads"):
        shutil.rmtree(work / old, ignore_errors=True)
    limited = lim = None
    if args.memory_limit and args.engine == "local":
        limited, lim = limited_run(args.memory_limit, robot_run, pool, work / "run-limited",
                                   cfg, ix_dir)
    t = time.perf_counter()
    if args.engine == "ray":
        from simdex.cascade.mine_ray import mine_distributed

        run = mine_distributed(robot_run, pool, work / "run", cfg, address=args.address,
                               shards=args.shards)
    else:
        run = mine(robot_run, pool, work / "run", cfg, index_dir=ix_dir, rebuild_index=True,
                   overwrite=True)
    wall = time.perf_counter() - t

    st = run["time_s"]
    peak = max(run["peak_rss_bytes"].values())
    n_run = run["counts"]["anchors"]
    # the target is every frame an anchor (stride 1), whatever stride the measured run used
    all_anchors = len(anchor_samples(robot, 1))
    per_anchor = (st.get("recall", 0) + st.get("rank", 0)) / max(1, n_run)
    projected = st.get("index", 0) + st.get("workers", 0) + per_anchor * all_anchors
    # the cgroup run has its own target row; under Ray the peak is the driver's alone
    no_mem_target = bool(args.memory_limit) or args.engine == "ray"
    rows = [
        {"measure": "pool / anchors of the measured run",
         "value": f"{pool.n_samples:,} samples ({pool.n_episodes:,} episodes) / {n_run:,} "
                  f"anchors (stride {args.stride})", "target": "", "met": ""},
        {"measure": "engine / Stage I index / batch",
         "value": f"{args.engine} / {run['recall_index']}, codes {rcfg.codes} / "
                  f"{args.batch:,} anchors", "target": "", "met": ""},
        {"measure": "index build (train, assign, write; first run); the worker processes' "
                    "start (each memory-maps the index and prepares its language lists)",
         "value": f"{st.get('index', 0):,.0f} s; {st.get('workers', 0):,.1f} s", "target": "",
         "met": ""},
        {"measure": "Stage I search / Stage II, per anchor",
         "value": f"{st.get('recall', 0) / max(1, n_run) * 1e3:.2f} / "
                  f"{st.get('rank', 0) / max(1, n_run) * 1e3:.2f} ms", "target": "", "met": ""},
        {"measure": "measured run wall time (whole `mine` call)", "value": f"{wall:,.0f} s",
         "target": "", "met": ""},
        {"measure": f"projected: {all_anchors:,} anchors (every moving sample of the "
                    f"{robot.n_samples:,}-sample anchor store), Stage I + II",
         "value": f"{projected / 60:,.1f} min (index build + workers' start + measured "
                  "time per anchor × anchors)", "target": "≤ 60 min",
         "met": "yes" if projected <= 3600 else "no"},
        {"measure": "peak memory (resident set, file pages of the memory-mapped index and "
                    "pool included)" + ("; the driver only, not the Ray shard actors"
                                        if args.engine == "ray" else ""),
         "value": f"{peak / 2**30:.2f} GiB",
         "target": "" if no_mem_target else "≤ 8 GiB",
         "met": "" if no_mem_target else "yes" if peak <= 8 * 2**30 else "no"},
    ]
    if lim is not None and limited is None:
        rows.append({"measure": f"the same run in a {args.memory_limit:g} GiB memory cgroup",
                     "value": f"failed ({lim.oom_kills} OOM kills; peak "
                              f"{lim.peak_bytes / 2**30:.2f} GiB)", "target": "≤ 8 GiB",
                     "met": "no"})
    if limited is not None:
        lt = limited["time_s"]
        l_per = (lt.get("recall", 0) + lt.get("rank", 0)) / max(1, n_run)
        l_proj = lt.get("index", 0) + lt.get("workers", 0) + l_per * all_anchors
        ok = lim.oom_kills == 0 and lim.peak_bytes <= 8 * 2**30
        rows += [
            {"measure": f"the same run, first, in a fresh process in a {args.memory_limit:g} "
                        "GiB memory cgroup (anonymous memory and page cache together; the "
                        "page cache dropped before; it builds the index too): peak usage, "
                        "peak resident set, OOM kills",
             "value": f"{lim.peak_bytes / 2**30:.2f} GiB; "
                      f"{max(limited['peak_rss_bytes'].values()) / 2**30:.2f} GiB; "
                      f"{lim.oom_kills} OOM kills", "target": "≤ 8 GiB",
             "met": "yes" if ok else "no"},
            {"measure": f"in the {args.memory_limit:g} GiB cgroup: index build, Stage I / Stage "
                        f"II per anchor, and the projection (index build and workers' start "
                        f"there + time per anchor × anchors)",
             "value": f"{lt.get('index', 0):,.0f} s, "
                      f"{lt.get('recall', 0) / max(1, n_run) * 1e3:.2f} / "
                      f"{lt.get('rank', 0) / max(1, n_run) * 1e3:.2f} ms; "
                      f"{l_proj / 60:,.1f} min", "target": "", "met": ""}]
    if args.engine == "local":
        t = time.perf_counter()
        # the same anchors again, the index loaded: what every batch after the first costs
        # in a long run (the first run's batches also pay for the fresh index's first reads)
        again = mine(robot_run, pool, work / "run2", cfg, index_dir=ix_dir, overwrite=True)
        rows.append({"measure": "second `mine` on the same pool: index time (loaded, checked); "
                                "then the workers' start",
                     "value": f"{again['time_s'].get('index', 0):.1f} s "
                              f"({again['index_status']}); "
                              f"{again['time_s'].get('workers', 0):.1f} s (whole call "
                              f"{time.perf_counter() - t:.0f} s)", "target": "≤ 10 s",
                     "met": "yes" if again["time_s"].get("index", 99) <= 10 else "no"})
        at, n_again = again["time_s"], max(1, again["counts"]["anchors"])
        a_per = (at.get("recall", 0) + at.get("rank", 0)) / n_again
        a_proj = st.get("index", 0) + at.get("workers", 0) + a_per * all_anchors
        # the same anchors on threads in one process (the engine before worker processes),
        # on the same machine at the same time: what the processes change, apart from how
        # fast the machine is today
        import simdex.cascade.mine as mine_mod

        saved = mine_mod.PROCESS_MIN_ANCHORS
        mine_mod.PROCESS_MIN_ANCHORS = 1 << 62
        try:
            th = mine(robot_run, pool, work / "run-threads", cfg, index_dir=ix_dir,
                      overwrite=True)
        finally:
            mine_mod.PROCESS_MIN_ANCHORS = saved
        tt = th["time_s"]
        t_per = (tt.get("recall", 0) + tt.get("rank", 0)) / max(1, th["counts"]["anchors"])
        same = th["files"]["candidates.parquet"] == again["files"]["candidates.parquet"]
        rows.append({"measure": "the second `mine` mines the same anchors: Stage I / Stage II "
                                "per anchor, and the projection (the first run's index build + "
                                "this run's workers' start and time per anchor × anchors; "
                                "information)",
                     "value": f"{at.get('recall', 0) / n_again * 1e3:.2f} / "
                              f"{at.get('rank', 0) / n_again * 1e3:.2f} ms; "
                              f"{a_proj / 60:,.1f} min",
                     "target": "", "met": ""})
        rows.append({"measure": "the same anchors again on threads in one process (the engine "
                                "before worker processes; index loaded): Stage I + II per "
                                "anchor, the processes' speed-up, and the same bytes",
                     "value": f"{t_per * 1e3:.2f} ms against {a_per * 1e3:.2f} ms: "
                              f"{t_per / max(a_per, 1e-12):.2f}×; candidates.parquet "
                              f"{'identical' if same else 'DIFFERENT'}",
                     "target": "", "met": ""})
        rec = Recall(rcfg, threads=2).build(pool, index_dir=ix_dir,
                                            include=pool_include(pool, cfg))
        a = anchor_samples(robot, 10)
        batch = a[np.linspace(0, len(a) - 1, 4096).astype(int)]
        from simdex.cascade.recall import pose_descriptors, pose_search

        qb = pose_descriptors(robot, batch)
        t = time.perf_counter()
        pose_search(rec.indexes, qb, rcfg.pose_k or rcfg.recall_k, rcfg.nprobe, 2)
        search_s = time.perf_counter() - t
        flops = probed_flops(rec.indexes, qb, rcfg.nprobe)
        rate = gemm_rate()
        rows.append({"measure": "compute floor of Stage I (FLOPs of the probed lists at this "
                                "machine's GEMM rate) vs achieved, per anchor",
                     "value": f"{flops / len(qb) / 1e6:.1f} MFLOP: floor "
                              f"{flops / rate / len(qb) * 1e3:.3f} ms at {rate / 1e9:.0f} "
                              f"GFLOP/s; achieved {search_s / len(qb) * 1e3:.3f} ms "
                              f"({flops / search_s / 1e9:.0f} GFLOP/s)", "target": "",
                     "met": ""})
        ov_a = a[np.linspace(0, len(a) - 1, min(args.overlap_anchors, len(a))).astype(int)]
        ov = cascade_vs_exact_stage1(pool, robot, ov_a, rec)
        rows.append({"measure": f"cascade with IVF Stage I vs with exact Stage I, final top-10 "
                                f"overlap ({len(ov_a)} anchors)", "value": f"{ov:.3f}",
                     "target": "≥ 0.95", "met": "yes" if ov >= 0.95 else "no"})
    rec_v = recall_vs_exact(pool, robot, rcfg, args.exact_queries)
    rows.append({"measure": f"Stage I recall vs exact search ({args.exact_queries} anchors, "
                            f"top {rcfg.recall_k})", "value": f"{rec_v:.3f}",
                 "target": "≥ 0.95", "met": "yes" if rec_v >= 0.95 else "no"})

    sub = synth_pool(work / "sub", args.sub_samples, SynthConfig(seed=2), workers=args.workers)
    sub = Store.open(sub.path)
    a = anchor_samples(robot, 10)
    a = a[np.linspace(0, len(a) - 1, min(args.sub_anchors, len(a))).astype(int)]
    sub_cfg = RecallConfig(recall_k=args.recall_k, use_language=False)
    c_top, c_s = cascade_top(sub, robot, a, sub_cfg, 10)
    e_top, e_s, by_motion = exhaustive_top(sub, robot, a, 10, motion_k=(1000,))
    overlap = float(np.mean([len(np.intersect1d(c, e)) / 10 for c, e in
                             zip(c_top, e_top, strict=True)]))
    pr = pose_ranks(sub, robot, a, e_top)
    within = ", ".join(f"{np.mean(pr <= k):.2f} within {k:,}" for k in (1000, 5000, 20000))
    rows += [
        {"measure": f"information: top-10 overlap, cascade vs exhaustive Stage II ({len(a)} "
                    f"anchors, {sub.n_samples:,}-sample pool, pose-only recall; the retired "
                    "target)", "value": f"{overlap:.3f}", "target": "", "met": ""},
        {"measure": "exhaustive top 10: exact pose rank (same subsample)",
         "value": f"median {np.median(pr):,.0f}; {within}", "target": "", "met": ""},
        {"measure": "exhaustive top 10 within the 1000 nearest by a motion distance "
                    "(sum of the 4 component distances over their medians; not the paper's)",
         "value": f"{by_motion[1000]:.2f}", "target": "", "met": ""},
        {"measure": "cascade vs exhaustive wall time (same subsample)",
         "value": f"{c_s:.1f} s vs {e_s:.1f} s: {e_s / c_s:.1f}× faster", "target": "",
         "met": ""},
    ]
    body = ("## Mining at scale (`simdex bench mine`)\n\n"
            f"Synthetic pool built with `synth_pool` in {build_s:,.0f} s (or reused). The "
            f"measured run mines every sample (stride {args.stride}) of a "
            f"{robot_run.n_samples:,}-sample synthetic anchor store; the projection scales its "
            f"time per anchor to a {robot.n_samples:,}-sample store (the paper's 1.35M robot "
            "samples). The index is built (and written beside the pool) by that run, and "
            "loaded by the second; 'index time' is the index and the idle rule, and the "
            "workers' start (each worker process memory-maps the index and prepares its "
            "language lists) is a row of its own, counted in the projection. "
            f"Load average at the end: {os.getloadavg()[0]:.1f}.\n\n"
            + table(rows, ["measure", "value", "target", "met"]) + "\n\n" + READING)
    print(body)
    if not args.no_write:
        print(f"written to {write_section('mine', body)}")
    return 0
