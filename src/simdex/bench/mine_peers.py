"""Stage I beside FAISS in one process: the same lists, the same anchors, the same top k.

``simdex bench mine --peers`` (:func:`stage1_peers`) takes the bimanual pose index the run
built (:class:`simdex.cascade.pose_index.PoseIndex`, float16 codes in IVF lists) and copies its
lists into two FAISS indexes, each vector into the list simdex put it in
(``faiss.contrib.ivf_tools.add_preassigned``):

- ``IndexIVFFlat``, inner product, the codes as float32 (the vectors simdex scores);
- ``IndexIVFScalarQuantizer`` at fp16 without residuals: the same float16 codes, stored as
  simdex stores them.

Every method searches the same queries for the same ``k`` in the same probed lists (FAISS
through ``search_preassigned`` with simdex's probes; its time includes the coarse scan, a
FAISS quantizer search of the same centroids, as simdex's includes its own), each at one
thread (the mining workers' setting). Recall is against exact search
(:func:`simdex.bench.mine._exact_topk`, the exact top k over every vector), and each time is
set against Stage I's compute floor: the FLOPs of scoring every probed vector once at this
machine's GEMM rate (:func:`simdex.bench.mine.gemm_rate`).
"""

from __future__ import annotations

import time

import numpy as np


def faiss_copies(ix) -> dict:
    """FAISS indexes holding ``ix``'s lists exactly (list ``l`` of each = list ``l`` of ``ix``):
    ``{"IndexIVFFlat": …, "IndexIVFScalarQuantizer fp16": …}``, ids the sample ids."""
    import faiss
    from faiss.contrib.ivf_tools import add_preassigned

    quant = faiss.IndexFlatL2(ix.dim)
    quant.add(ix.centroids)
    flat = faiss.IndexIVFFlat(quant, ix.dim, ix.nlist, faiss.METRIC_INNER_PRODUCT)
    sq = faiss.IndexIVFScalarQuantizer(quant, ix.dim, ix.nlist, faiss.ScalarQuantizer.QT_fp16,
                                       faiss.METRIC_INNER_PRODUCT)
    sq.by_residual = False  # the vectors themselves, as fp16: simdex's codes exactly
    for index in (flat, sq):
        index.is_trained = True
    for lst in range(ix.nlist):
        lo, hi = int(ix.offsets[lst]), int(ix.offsets[lst + 1])
        if hi == lo:
            continue
        x = np.ascontiguousarray(ix.list_block(lst).T, np.float32)      # (n_l, dim)
        a = np.full(hi - lo, lst, np.int64)
        ids = np.ascontiguousarray(np.asarray(ix.ids)[lo:hi], np.int64)
        for index in (flat, sq):
            add_preassigned(index, x, a, ids)
    return {"quantizer": quant, "IndexIVFFlat": flat, "IndexIVFScalarQuantizer fp16": sq}


def _timed(f, reps: int) -> tuple[float, object]:
    """Best wall time of ``reps`` calls of ``f`` and its last result."""
    best, out = float("inf"), None
    for _ in range(reps):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return best, out


def stage1_peers(ix, q: np.ndarray, k: int, nprobe: int, exact: np.ndarray, reps: int = 3
                 ) -> list[dict]:
    """simdex's Stage I (both scans) and FAISS's IVF scans on ``ix``'s lists, side by side.

    Parameters
    ----------
    ix : the bimanual :class:`~simdex.cascade.pose_index.PoseIndex` (IVF)
    q : float32 ``(a, ix.dim)`` bimanual queries;  k, nprobe : as Stage I searches
    exact : int64 ``(e, k)``, the exact top k of the first ``e`` queries (recall reference)

    Returns
    -------
    rows : per method, ms per anchor (best of ``reps``), recall vs exact on the first ``e``
        queries, the time against the compute floor and against ``IndexIVFFlat``
    """
    import faiss
    from faiss.contrib.ivf_tools import search_preassigned
    from threadpoolctl import threadpool_limits

    from simdex.bench.mine import gemm_rate
    from simdex.cascade.pose_index import one_thread

    q = np.ascontiguousarray(q, np.float32)
    copies = faiss_copies(ix)
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        with one_thread():
            rate = gemm_rate(1.0)
        flops = float(np.diff(ix.offsets)[ix.probe(q, nprobe)].sum()) * 2 * ix.dim
        got: dict[str, tuple[float, np.ndarray]] = {}
        for scan in ("numba", "numpy"):
            s, (ids, _) = _timed(lambda scan=scan: ix.search(q, k, nprobe, threads=1,
                                                             scan=scan), reps)
            got[f"simdex Stage I ({scan} survivor pass, exact re-score)"] = (s, ids)
        probes = ix.probe(q, nprobe)
        for name in ("IndexIVFFlat", "IndexIVFScalarQuantizer fp16"):
            index = copies[name]
            index.nprobe = probes.shape[1]

            def run(index=index):
                with threadpool_limits(1):
                    copies["quantizer"].search(q, nprobe)  # the coarse scan, as a user's search
                return search_preassigned(index, q, k, probes)[1]

            s, ids = _timed(run, reps)
            got[f"FAISS {name} (float32 heap, no re-score)"] = (s, ids)
    finally:
        faiss.omp_set_num_threads(before)
    flat_s = got["FAISS IndexIVFFlat (float32 heap, no re-score)"][0]
    e = len(exact)
    rows = []
    for name, (s, ids) in got.items():
        hit = np.mean([len(np.intersect1d(g, x[x >= 0])) / max(1, (x >= 0).sum())
                       for g, x in zip(ids[:e], exact, strict=True)])
        rows.append({"method": name, "ms/anchor": round(s / len(q) * 1e3, 3),
                     "recall vs exact": round(float(hit), 4),
                     "× compute floor": round(s / (flops / rate), 2),
                     "speed-up over IndexIVFFlat": round(flat_s / s, 2)})
    numba_ids = got["simdex Stage I (numba survivor pass, exact re-score)"][1]
    numpy_ids = got["simdex Stage I (numpy survivor pass, exact re-score)"][1]
    rows.append({"method": "compute floor (probed FLOPs at this machine's one-thread GEMM rate)",
                 "ms/anchor": round(flops / rate / len(q) * 1e3, 3),
                 "recall vs exact": "", "× compute floor": 1.0,
                 "speed-up over IndexIVFFlat": round(flat_s / (flops / rate), 2)})
    rows.append({"method": "the two simdex scans return the same ids", "ms/anchor":
                 "yes" if np.array_equal(numba_ids, numpy_ids) else "NO",
                 "recall vs exact": "", "× compute floor": "",
                 "speed-up over IndexIVFFlat": ""})
    return rows


def run_peers(args, pool, robot, rcfg, ix_dir) -> str:
    """``simdex bench mine --peers N``: the section's body, for ``N`` bimanual anchors (every
    10th sample of the anchor store, spread evenly), recall on ``--exact-queries`` of them."""
    from simdex.bench import table
    from simdex.bench.mine import _exact_topk
    from simdex.cascade.mine import MineConfig, anchor_samples, pool_include
    from simdex.cascade.recall import PARTS, Recall, pose_descriptors, query_hands

    cfg = MineConfig(stages=("recall", "rank"), recall=rcfg)
    rec = Recall(rcfg).build(pool, index_dir=ix_dir, include=pool_include(pool, cfg))
    name, bits, cols = PARTS[0]
    ix = rec.indexes[name]
    if ix.centroids is None:
        from simdex.errors import SimdexError

        raise SimdexError(f"{pool.path}: --peers compares IVF lists, and this pool's "
                          f"{ix.ntotal:,} bimanual samples are searched exactly (RecallConfig."
                          "exact_max); use a larger pool (--samples)")
    a = anchor_samples(robot, 10)
    desc = pose_descriptors(robot, a)
    desc = desc[query_hands(desc) == bits]
    desc = desc[np.linspace(0, len(desc) - 1, min(args.peers, len(desc))).astype(int)]
    k = rcfg.pose_k or rcfg.recall_k
    e = min(args.exact_queries, len(desc))
    exact = _exact_topk(pool, rec.indexed, desc[:e], k, codes=rcfg.codes)
    rows = stage1_peers(ix, desc[:, cols], k, rcfg.nprobe, exact)
    return ("## Stage I beside FAISS on the same lists (`simdex bench mine --peers`)\n\n"
            f"{pool.n_samples:,}-sample synthetic pool; the bimanual pose index "
            f"({ix.kind}, {ix.ntotal:,} vectors, codes {ix.codes}) copied list by list into "
            f"FAISS; {len(desc):,} bimanual anchors, top {k}, nprobe {rcfg.nprobe}, one thread "
            f"each, best of 3; recall against exact search on {e} of them. FAISS searches "
            "simdex's probed lists (`search_preassigned`), its coarse scan timed with it. "
            "Peers are built outside any memory limit (the float32 copy alone holds "
            f"{ix.ntotal * ix.dim * 4 / 2**30:.1f} GiB).\n\n"
            + table(rows, ["method", "ms/anchor", "recall vs exact", "× compute floor",
                           "speed-up over IndexIVFFlat"]))
