"""Stage I's pose index: descriptors in IVF lists, scanned a list at a time by matrix products.

    >>> cent = PoseIndex.train(sample, nlist=1024, seed=0)           # doctest: +SKIP
    >>> index = PoseIndex(30, cent).add(ids, vectors)                # doctest: +SKIP
    >>> ids, score = index.search(queries, k=1000, nprobe=16)       # doctest: +SKIP

FAISS trains the partition (k-means) and assigns every vector to its list. The search is a
batched scan: for each list, the descriptors are multiplied in one BLAS product with every
query of the batch that probes that list, not scanned once per query. Each list is stored
dimension-major (``(dim, n_l)``, :attr:`PoseIndex.packed`): the product of a few queries with
a ``(dim, n_l)`` block runs about twice as fast in OpenBLAS as with the ``(n_l, dim)``
transpose, which it repacks on every call (1.9–2.0 against 2.5–2.6 ms per anchor, the 32M
benchmark index, one thread, the same lists returned). The product runs in numpy's BLAS or
torch's, whichever this machine runs faster (:func:`scan_product`). On the 32M benchmark
pool this is about as fast as FAISS's own per-query scan of the same lists (``IndexIVFFlat``,
``docs/benchmarks.md``), and it is what makes a list exact and the same whatever the batch or
the shards (below), which FAISS's float32 heap does not promise. ``centroids=None`` gives one
list: exact search.

**What a search returns.** For each query, the exact top ``k`` of the vectors in its
``nprobe`` probed lists, ordered by (exact score desc, sample id asc), where the exact score is
the inner product of the stored vector (float32, or the float16 codes of :data:`CODES`) with
the float32 query, summed in float64 in a fixed order (:func:`exact_scores`). The result
depends only on the query, the centroids and the probed vectors, never on the batch, the
scan order or how the pool is split into shards: a union of shard indexes that share the
centroids returns, after merging, what one index would.

**How it stays exact.** A float32 product of two vectors of norm ≤ √2 and dimension ≤ 30 is
off by less than ``SCORE_EPS``. Each query's first probed list gives a threshold, the k-th
best float32 score in it; every probed vector whose float32 score is within ``2·SCORE_EPS`` of
it survives the scan (so does every vector of the exact top k), and the survivors are re-scored
exactly. The other lists are then scanned in one pass, list by list; whenever the survivors
held pass ``16·k`` per query, every threshold is raised to the k-th best score its query holds
and the rest are dropped. That is the ``numpy`` survivor pass; the default, ``numba``
(:mod:`simdex.cascade.pose_scan`), compares, re-scores exactly and keeps each query's
candidates in one compiled loop over each product, its threshold one ``SCORE_EPS`` below the
k-th exact score found; both return the same bytes (``scan=``, :data:`SCANS`).
"""

from __future__ import annotations

import functools
import os
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager

import numpy as np

from simdex.errors import SimdexError
from simdex.io import thread_map

SCORE_EPS = 8e-6
"""Bound on the float32 error of a ≤ 30-D inner product of vectors of norm ≤ √2
(``30 · 2⁻²⁴ · 2 ≈ 3.6e-6``, with a margin)."""

CHUNK = 32768
"""Longest run of a list's vectors scanned in one product (lists longer than this are split)."""
RUN = 512
"""Consecutive queries searched together: they share their list scans, and their survivors
are sorted and compacted together. It bounds the survivors a thread holds (at most 16·k per
query between compactions: ~160 MB for 512 queries at k = 1000, against 2.6 GB for a whole
batch of 8,192 on one thread); on the 32M benchmark index, 512, 2,048 and 4,096 searched at
the same speed within this machine's noise (1.4–1.5 ms per anchor, 2 threads)."""
MAX_ELEMS = 1 << 24
"""Largest score matrix one product makes (64 MB of float32)."""


def _to_float32(block: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """A 2-D ``block`` as float32, exactly; float16 codes through torch's vectorised cast.

    numpy converts float16 element by element (about 0.5 G values/s here); torch's cast uses
    the CPU's F16C instructions, about 10× faster, and Stage I converts every probed list once
    per pass. ``out`` (at least ``block.size`` float32, C-contiguous) is reused when given.
    """
    if block.dtype == np.float32:
        return block
    import torch

    with warnings.catch_warnings():  # read-only codes (memory-mapped): torch only reads them
        warnings.simplefilter("ignore", UserWarning)
        src = torch.from_numpy(np.ascontiguousarray(block))
    if out is None:
        return src.to(torch.float32).numpy()
    dst = out.reshape(-1)[:block.size].reshape(block.shape)
    torch.from_numpy(dst).copy_(src)
    return dst


@contextmanager
def one_thread():
    """BLAS and torch at one thread each for the block (restored after).

    The search's products are small (a list against the queries that probe it) and run on
    the search's own threads: a multi-threaded BLAS call of that size costs more to wake its
    threads than it saves. The float16 casts are torch calls, and torch resets its own pool
    on every parallel call (threadpoolctl's limit does not hold for it). Measured on a
    1M-sample pool with both cores busy: one search thread with BLAS and torch at their
    defaults, 16.5 ms per anchor; torch at one thread, 5.4 ms. On a quiet machine it changes
    nothing.
    """
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        torch.set_num_threads(before)


def _numpy_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a @ b


def _torch_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import torch

    return (torch.from_numpy(np.ascontiguousarray(a)) @ torch.from_numpy(b)).numpy()


PRODUCTS = {"numpy": _numpy_product, "torch": _torch_product}
"""The list scan's float32 product ``(m, d) @ (d, n)``: numpy's BLAS (OpenBLAS) or torch's
(MKL / oneDNN). Either is a float32 product within :data:`SCORE_EPS` of the exact score, and
the survivors are re-scored exactly, so a search returns the same bytes with either."""


def _torch_full_precision() -> bool:
    """torch's float32 products are IEEE float32 (no bf16 / tf32 shortcut a user may have
    allowed, which would void :data:`SCORE_EPS`)."""
    import torch

    mk = getattr(getattr(torch.backends, "mkldnn", None), "matmul", None)
    return (torch.get_float32_matmul_precision() == "highest"
            and getattr(mk, "fp32_precision", "none") in ("none", "ieee"))


def scan_product() -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The faster of :data:`PRODUCTS` on this machine, timed once per process on a list
    scan's shape (8 queries against 16,384 30-D vectors).

    Which BLAS wins depends on the CPU: on the Xeon of ``docs/benchmarks.md`` (2026-12-21)
    OpenBLAS ran that shape at 20 GFLOP/s and torch at 81, Stage I 2.5 against 2.9 ms per
    anchor (one thread, the 32M index, the same lists). ``SIMDEX_SCAN_PRODUCT`` (``numpy`` or
    ``torch``) fixes the choice, for measurements. torch is used only at full float32
    precision.
    """
    name = _chosen_product()
    return PRODUCTS[name if name == "numpy" or _torch_full_precision() else "numpy"]


@functools.lru_cache(maxsize=1)
def _chosen_product() -> str:
    """The name :func:`scan_product` starts from: forced by the environment, else timed."""
    forced = os.environ.get("SIMDEX_SCAN_PRODUCT") or None
    if forced is not None and forced not in PRODUCTS:
        raise SimdexError(f"SIMDEX_SCAN_PRODUCT must be one of {sorted(PRODUCTS)}, "
                          f"not {forced!r}")
    return forced or _time_products()


def _time_products(reps: int = 20) -> str:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 30)).astype(np.float32)
    b = rng.normal(size=(30, 16384)).astype(np.float32)
    best = {}
    for name, f in PRODUCTS.items():
        f(a, b)  # first call: library load, thread pools
        t = []
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(reps):
                f(a, b)
            t.append(time.perf_counter() - t0)
        best[name] = min(t)
    return min(best, key=best.get)


EXACT_BLOCK = 4096
"""Rows :func:`exact_scores` works on at once (about 1 MB of float64: in cache)."""


def exact_scores(vectors: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Inner products ``(m,)`` float64 of ``vectors (m, d)`` (float16 or float32) with
    ``query`` float32, one ``(d,)`` for all rows or one ``(m, d)`` per row.

    Products of float32 are exact in float64 and the sum runs over the columns in a fixed
    order, so a pair's score never depends on the index layout, the batch or the shard.
    """
    vectors, query = np.asarray(vectors), np.asarray(query)
    acc = np.empty(len(vectors))
    for lo in range(0, len(vectors), EXACT_BLOCK):  # blocks that stay in cache
        q = query if query.ndim == 1 else query[lo:lo + EXACT_BLOCK]
        p = _to_float32(vectors[lo:lo + EXACT_BLOCK]).astype(np.float64) * q.astype(np.float64)
        cols = np.ascontiguousarray(p.T)  # (d, m): each column summed as one contiguous row
        a = acc[lo:lo + len(p)]
        a[:] = cols[0]
        for j in range(1, len(cols)):
            a += cols[j]
    return acc


SCANS = ("numba", "numpy")
"""What follows a list's product in :meth:`PoseIndex.search`: ``numba``, one compiled pass
that compares, keeps and re-scores exactly (:mod:`simdex.cascade.pose_scan`); ``numpy``, the
survivors held, compacted and re-scored by numpy calls. The same bytes with either."""


def default_scan() -> str:
    """``SIMDEX_POSE_SCAN`` (one of :data:`SCANS`) if set, else ``numba``."""
    name = os.environ.get("SIMDEX_POSE_SCAN") or "numba"
    if name not in SCANS:
        raise SimdexError(f"SIMDEX_POSE_SCAN must be one of {list(SCANS)}, not {name!r}")
    return name


CODES = ("float16", "float32")
"""How a pose index stores its vectors. float16 halves the memory; its rounding (≤ 2⁻¹¹
relative) is below that of the float16 positions the descriptors are computed from, and the
exact score is defined on the stored codes, so every guarantee below holds for either."""


class PoseIndex:
    """Vectors ``(n, dim)`` with int64 ids, in ``nlist`` lists.

    Parameters
    ----------
    dim : vector dimension
    centroids : float32 ``(nlist, dim)`` from :meth:`train`, or None for one list (exact)
    codes : how the vectors are stored, one of :data:`CODES` (queries stay float32)

    Attributes
    ----------
    ids : int64 ``(n,)``, in list order (each list sorted by id); a vector's *position* is its
        place in this order
    packed : ``codes`` ``(n · dim,)``, the vectors list by list, each list dimension-major:
        list ``l`` is ``packed[offsets[l]·dim : offsets[l+1]·dim].reshape(dim, n_l)``
        (:meth:`list_block`; :meth:`rows` gathers vectors by position). ``ids`` and
        ``packed`` are in memory or memory-mapped (:func:`simdex.cascade.index_cache.load`)
    offsets : int64 ``(nlist + 1,)``, list ``l`` holds positions ``offsets[l]:offsets[l+1]``
    """

    def __init__(self, dim: int, centroids: np.ndarray | None = None, codes: str = "float32"):
        if codes not in CODES:
            raise ValueError(f"codes must be one of {CODES}, not {codes!r}")
        self.dim = dim
        self.codes = codes
        self.centroids = None if centroids is None else np.ascontiguousarray(centroids,
                                                                             np.float32)
        self.ids = np.zeros(0, np.int64)
        self.packed = np.zeros(0, codes)
        self.offsets = np.zeros(self.nlist + 1, np.int64)
        self._quantizer = None

    @property
    def nlist(self) -> int:
        return 1 if self.centroids is None else len(self.centroids)

    @property
    def ntotal(self) -> int:
        return len(self.ids)

    @property
    def kind(self) -> str:
        return "flat" if self.centroids is None else f"ivf{self.nlist}"

    # -- the packed layout ------------------------------------------------------------------
    def flat_positions(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where positions ``pos (m,)`` start in :attr:`packed` and the stride between their
        coordinates (their list's length): coordinate ``j`` of ``pos[i]`` is
        ``packed[start[i] + j * stride[i]]``. Both int64 ``(m,)``."""
        pos = np.asarray(pos, np.int64)
        lst = np.searchsorted(self.offsets, pos, side="right") - 1
        lo = self.offsets[lst]
        return lo * self.dim + (pos - lo), self.offsets[lst + 1] - lo

    def rows(self, pos: np.ndarray) -> np.ndarray:
        """The vectors at positions ``pos (m,)``, as ``codes`` ``(m, dim)``."""
        start, stride = self.flat_positions(pos)
        packed = np.asarray(self.packed).view(np.ndarray)
        out = np.empty((len(start), self.dim), self.codes)
        for j in range(self.dim):  # one gather per coordinate: no (m, dim) index array
            out[:, j] = packed[start + j * stride]
        return out

    def put_rows(self, packed: np.ndarray, pos: np.ndarray, vectors: np.ndarray) -> None:
        """Write ``vectors (m, dim)`` at positions ``pos (m,)`` of ``packed`` (this index's
        layout, e.g. a memory-mapped file being built): the inverse of :meth:`rows`."""
        start, stride = self.flat_positions(pos)
        for j in range(self.dim):
            packed[start + j * stride] = vectors[:, j]

    def list_block(self, lst: int) -> np.ndarray:
        """List ``lst``'s vectors, dimension-major: a ``(dim, n_l)`` view of :attr:`packed`."""
        lo, hi = int(self.offsets[lst]), int(self.offsets[lst + 1])
        # a memory-mapped index sliced as a plain array: np.memmap's slicing costs ~50 µs
        return np.asarray(self.packed).view(np.ndarray)[lo * self.dim:hi * self.dim].reshape(
            self.dim, hi - lo)

    @staticmethod
    def pack(vectors: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """``vectors (n, dim)`` in list order, as :attr:`packed` ``(n · dim,)``."""
        n, dim = vectors.shape
        out = np.empty(n * dim, vectors.dtype)
        for lo, hi in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True):
            out[lo * dim:hi * dim].reshape(dim, hi - lo)[:] = vectors[lo:hi].T
        return out

    # -- building -------------------------------------------------------------------------
    @staticmethod
    def train(sample: np.ndarray, nlist: int, seed: int = 0, niter: int = 20) -> np.ndarray:
        """k-means centroids ``(nlist, dim)`` float32 of a training ``sample (m, dim)`` (FAISS)."""
        import faiss

        sample = np.ascontiguousarray(sample, np.float32)
        km = faiss.Kmeans(sample.shape[1], nlist, niter=niter, seed=seed, verbose=False,
                          min_points_per_centroid=1, max_points_per_centroid=1 << 30)
        km.train(sample)
        return np.asarray(km.centroids, np.float32)

    def assign(self, vectors: np.ndarray) -> np.ndarray:
        """List of each vector ``(m,)`` int64: its nearest centroid (FAISS, L2)."""
        if self.centroids is None:
            return np.zeros(len(vectors), np.int64)
        if self._quantizer is None:
            import faiss

            self._quantizer = faiss.IndexFlatL2(self.dim)
            self._quantizer.add(self.centroids)
        _, lst = self._quantizer.search(np.ascontiguousarray(vectors, np.float32), 1)
        return lst[:, 0].astype(np.int64)

    def add(self, ids: np.ndarray, vectors: np.ndarray, lists: np.ndarray | None = None
            ) -> PoseIndex:
        """Add vectors ``(m, dim)`` with their ids ``(m,)`` (precomputed ``lists`` optional).

        Use :class:`IndexBuilder` to add many blocks without holding two copies of them.
        """
        b = IndexBuilder(self)
        b.add(ids, vectors, lists)
        if self.ntotal:
            b.add(self.ids, self.rows(np.arange(self.ntotal)),
                  np.repeat(np.arange(self.nlist), np.diff(self.offsets)))
        return b.finish()

    # -- search ---------------------------------------------------------------------------
    def probe(self, queries: np.ndarray, nprobe: int) -> np.ndarray:
        """The lists each query visits ``(a, nprobe)``, nearest centroid first (ties by list).

        Distances are computed in float64 so the choice does not depend on the batch.
        """
        if self.centroids is None:
            return np.zeros((len(queries), 1), np.int64)
        nprobe = min(nprobe, self.nlist)
        c = self.centroids.astype(np.float64)
        d = (c * c).sum(1)[None, :] - 2.0 * (np.asarray(queries, np.float64) @ c.T)
        if nprobe < self.nlist:
            part = np.argpartition(d, nprobe - 1, axis=1)[:, :nprobe]
        else:
            part = np.broadcast_to(np.arange(self.nlist), d.shape)
        dd = np.take_along_axis(d, part, axis=1)
        order = np.lexsort((part, dd), axis=1)
        return np.take_along_axis(part, order, axis=1).astype(np.int64)

    def search(self, queries: np.ndarray, k: int, nprobe: int = 1, threads: int = 1,
               scan: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The exact top ``k`` of each query's probed vectors (see the module docstring).

        Parameters
        ----------
        queries : float32 ``(a, dim)``
        k : list length (shorter where fewer vectors are probed)
        nprobe : lists visited per query (ignored by a one-list index)
        threads : the batch is cut into this many runs of consecutive queries, each searched
            by a thread of its own (each with one BLAS and one torch thread, set here), in
            sub-runs of :data:`RUN`; consecutive anchors probe the same lists, so a sub-run
            still shares most of its list scans. A query's result does not depend on the
            others, so it does not depend on this or on the batch either
        scan : what follows each list's product, one of :data:`SCANS` (default
            :func:`default_scan`): the same ids and scores, bit for bit, with either

        Returns
        -------
        ids : int64 ``(a, k)``, −1 pads;  score : float64 ``(a, k)``, −inf pads
        """
        q = np.ascontiguousarray(queries, np.float32)
        a = len(q)
        ids = np.full((a, k), -1, np.int64)
        score = np.full((a, k), -np.inf)
        if a == 0 or k == 0 or self.ntotal == 0:
            return ids, score
        scan = scan or default_scan()
        if scan not in SCANS:
            raise ValueError(f"scan must be one of {SCANS}, not {scan!r}")
        search_run = self._search_run_numba if scan == "numba" else self._search_run
        chunks = self._chunk_table()
        probes = self.probe(q, nprobe)

        def run(r: np.ndarray) -> None:
            # sub-runs of consecutive queries: each one's survivors stay small enough to be
            # sorted and compacted in cache; a sub-run still shares its list scans
            for lo in range(0, len(r), RUN):
                part = r[lo:lo + RUN]
                ids[part], score[part] = search_run(q[part], probes[part], k, chunks)

        # runs of queries, not lists, per thread: the compaction of survivors is then
        # parallel too (with the lists split instead it ran on one core, ~30 % of the time;
        # 1.84 against 2.40 ms per query on the 32M benchmark index)
        with one_thread():
            thread_map(run, np.array_split(np.arange(a), min(max(1, threads), a)), threads)
        return ids, score

    def _chunk_table(self) -> tuple[np.ndarray, ...]:
        """Every list cut into chunks of at most :data:`CHUNK` vectors: each chunk's bounds
        ``lo, hi`` and list, and each list's first chunk and chunk count (all int64)."""
        sizes = np.diff(self.offsets)
        n_chunks = np.maximum(1, -(-sizes // CHUNK)) * (sizes > 0)
        first_chunk = np.concatenate([[0], np.cumsum(n_chunks)[:-1]])
        lst = np.repeat(np.arange(self.nlist), n_chunks)
        within = np.arange(len(lst)) - first_chunk[lst]
        chunk_lo = self.offsets[lst] + within * CHUNK
        chunk_hi = np.minimum(chunk_lo + CHUNK, self.offsets[lst + 1])
        return chunk_lo, chunk_hi, lst, first_chunk, n_chunks

    @staticmethod
    def _work_items(probes: np.ndarray, chunks: tuple
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The (query, chunk) work items of queries with ``probes (a, nprobe)``: every chunk
        of every probed list (an empty list has none), as query ``(w,)`` and chunk ``(w,)``
        int64, and ``(w,)`` bool marking each query's first chunk of its nearest list."""
        _, _, _, first_chunk, n_chunks = chunks
        a = len(probes)
        qi = np.repeat(np.arange(a), probes.shape[1])
        lists = probes.ravel()
        reps = n_chunks[lists]
        qi, lists = np.repeat(qi, reps), np.repeat(lists, reps)
        within = np.arange(len(qi)) - np.repeat(np.cumsum(reps) - reps, reps)
        chunk = first_chunk[lists] + within
        per_query = np.bincount(qi, minlength=a)
        is_first = np.zeros(len(qi), bool)
        is_first[(np.cumsum(per_query) - per_query)[per_query > 0]] = True
        return qi, chunk, is_first

    def _search_run_numba(self, q: np.ndarray, probes: np.ndarray, k: int, chunks: tuple
                          ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`search` of queries ``q (a, dim)`` with their ``probes (a, nprobe)``: each
        list's product, then the compiled survivor pass (:mod:`simdex.cascade.pose_scan`)."""
        from simdex.cascade.pose_scan import finish, new_buffers, scan_scores

        chunk_lo, chunk_hi, chunk_list, _, _ = chunks
        qi, chunk, is_first = self._work_items(probes, chunks)
        buf_s, buf_id, buf_n, kth, floor = new_buffers(len(q), k)
        buf32 = np.empty(CHUNK * self.dim, np.float32) if self.codes != "float32" else None
        product = scan_product()
        all_ids = np.asarray(self.ids).view(np.ndarray)
        # each query's nearest list first: its heap fills with good scores, so the threshold
        # is high before the other lists are scanned
        for first, sel in ((True, np.flatnonzero(is_first)), (False, np.flatnonzero(~is_first))):
            sel = sel[np.argsort(chunk[sel], kind="stable")]
            for grp in np.split(sel, np.flatnonzero(np.diff(chunk[sel])) + 1):
                if not len(grp):
                    continue
                c = int(chunk[grp[0]])
                lo, hi, lst = int(chunk_lo[c]), int(chunk_hi[c]), int(chunk_list[c])
                l0 = int(self.offsets[lst])
                VT = _to_float32(self.list_block(lst)[:, lo - l0:hi - l0], buf32)
                cid = all_ids[lo:hi]
                step = max(1, MAX_ELEMS // max(1, hi - lo))
                for g in range(0, len(grp), step):
                    qs = qi[grp[g:g + step]]
                    S = product(q[qs], VT)                          # (|qs|, hi - lo)
                    if first and hi - lo >= k:  # the first chunk's k-th float32 score
                        floor[qs] = np.partition(S, hi - lo - k, axis=1)[:, hi - lo - k] \
                            - 2.0 * SCORE_EPS
                    scan_scores(S, qs, VT, q, cid, buf_s, buf_id, buf_n, kth, floor, k,
                                SCORE_EPS)
        return finish(buf_s, buf_id, buf_n, k)

    def _search_run(self, q: np.ndarray, probes: np.ndarray, k: int, chunks: tuple
                    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`search` of queries ``q (a, dim)`` with their ``probes (a, nprobe)``: the
        survivors held, compacted and re-scored in numpy."""
        a = len(q)
        chunk_lo, chunk_hi, chunk_list, _, _ = chunks
        ids = np.full((a, k), -1, np.int64)
        score = np.full((a, k), -np.inf)
        # each query's first chunk of its nearest list sets its threshold; the rest follow
        qi, chunk, is_first = self._work_items(probes, chunks)

        thr = np.full(a, -np.inf, np.float32)
        buf: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (query, position, score)
        held = 0

        def grouped() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            """The survivors sorted by query, and each query's segment bounds (a + 1,)."""
            bq, bp, bs = (np.concatenate([b[i] for b in buf]) for i in range(3))
            # small integer keys sort by radix: linear in the survivors
            o = np.argsort(bq.astype(np.uint16) if a <= 1 << 16 else bq, kind="stable")
            bq, bp, bs = bq[o], bp[o], bs[o]
            return bq, bp, bs, np.searchsorted(bq, np.arange(a + 1))

        def kth(s: np.ndarray) -> float:
            return float(np.partition(s, len(s) - k)[len(s) - k]) if len(s) >= k else -np.inf

        def compact() -> None:
            """Raise each query's threshold to the k-th best score it holds; drop the rest."""
            nonlocal buf, held
            bq, bp, bs, seg = grouped()
            for j in range(a):
                thr[j] = max(thr[j], kth(bs[seg[j]:seg[j + 1]]))
            keep = bs >= thr[bq] - 2 * SCORE_EPS
            buf, held = [(bq[keep], bp[keep], bs[keep])], int(keep.sum())

        def scan_group(grp: np.ndarray, set_threshold: bool) -> list:
            """One chunk against every query of ``grp`` that probes it: the survivors."""
            c = int(chunk[grp[0]])
            lo, hi, lst = int(chunk_lo[c]), int(chunk_hi[c]), int(chunk_list[c])
            l0 = int(self.offsets[lst])
            VT = _to_float32(self.list_block(lst)[:, lo - l0:hi - l0], buf32)  # (dim, hi - lo)
            step = max(1, MAX_ELEMS // max(1, hi - lo))
            out = []
            for g in range(0, len(grp), step):
                qs = qi[grp[g:g + step]]
                S = product(q[qs], VT)                              # (|qs|, hi - lo)
                if set_threshold and hi - lo >= k:
                    thr[qs] = np.partition(S, hi - lo - k, axis=1)[:, hi - lo - k]
                # (2-D np.nonzero is several times slower than flatnonzero + divmod)
                hit = np.flatnonzero(S >= (thr[qs] - 2 * SCORE_EPS)[:, None])
                r, col = np.divmod(hit, hi - lo)
                out.append((qs[r], lo + col, S.ravel()[hit]))
            return out

        buf32 = np.empty(CHUNK * self.dim, np.float32) if self.codes != "float32" else None
        product = scan_product()

        def scan(sel: np.ndarray, set_threshold: bool) -> None:
            nonlocal held
            if not len(sel):
                return
            sel = sel[np.argsort(chunk[sel], kind="stable")]
            bounds = np.flatnonzero(np.diff(chunk[sel])) + 1
            groups = np.split(sel, bounds)
            for g in groups:
                items = scan_group(g, set_threshold)
                buf.extend(items)
                held += sum(len(x[0]) for x in items)
                if held > 16 * k * a:  # memory stays bounded whatever the first lists gave
                    compact()

        scan(np.flatnonzero(is_first), True)
        # then every other probed list in one pass, each list scanned once for all the
        # queries that probe it. Rounds of growing size (probes 2-4, 5-16, 17-32), with the
        # thresholds raised between them, kept fewer survivors but scanned a list up to
        # once per round: 2.35 against 2.05 ms per anchor (the 32M benchmark index, one
        # thread, side by side, the same lists)
        scan(np.flatnonzero(~is_first), False)
        if not held:
            return ids, score
        bq, bp, bs, seg = grouped()
        # only what can still be in the exact top k is re-scored, all queries at once
        last = np.full(a, -np.inf, np.float32)
        for j in np.flatnonzero(np.diff(seg) > k):
            last[j] = kth(bs[seg[j]:seg[j + 1]])
        keep = bs >= last[bq] - 2 * SCORE_EPS
        bq, bp = bq[keep], bp[keep]
        seg = np.searchsorted(bq, np.arange(a + 1))
        # consecutive queries share most survivors: each position gathered once, in order
        uniq, inv = np.unique(bp, return_inverse=True)
        ex = exact_scores(self.rows(uniq)[inv], q[bq])
        cand = self.ids[bp]
        for j in range(a):
            lo, hi = seg[j], seg[j + 1]
            if lo == hi:
                continue
            top = lo + np.lexsort((cand[lo:hi], -ex[lo:hi]))[:k]
            ids[j, :len(top)], score[j, :len(top)] = cand[top], ex[top]
        return ids, score


class IndexBuilder:
    """Adds blocks of vectors to an empty :class:`PoseIndex`, then lays them out by list.

    Each block is assigned as it arrives; :meth:`finish` moves the blocks into list order one
    at a time, freeing each as it goes (peak: the blocks plus the finished arrays).
    """

    def __init__(self, index: PoseIndex):
        self.index = index
        self.blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, ids: np.ndarray, vectors: np.ndarray, lists: np.ndarray | None = None
            ) -> None:
        vectors = np.ascontiguousarray(vectors, self.index.codes)
        if vectors.ndim != 2 or vectors.shape[1] != self.index.dim:
            raise ValueError(f"vectors of shape {vectors.shape}, index dim {self.index.dim}")
        lists = self.index.assign(vectors) if lists is None else np.asarray(lists, np.int64)
        self.blocks.append((np.asarray(ids, np.int64), vectors, lists))

    def finish(self) -> PoseIndex:
        ix = self.index
        counts = np.zeros(ix.nlist, np.int64)
        for _, _, lists in self.blocks:
            counts += np.bincount(lists, minlength=ix.nlist)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        n = int(offsets[-1])
        ids = np.empty(n, np.int64)
        vectors = np.empty((n, ix.dim), ix.codes)
        cursor = offsets[:-1].copy()
        while self.blocks:
            bid, bvec, blist = self.blocks.pop(0)
            order = np.argsort(blist, kind="stable")
            sl = blist[order]
            start = np.searchsorted(sl, np.arange(ix.nlist))
            per = np.bincount(sl, minlength=ix.nlist)
            dest = cursor[sl] + (np.arange(len(sl)) - start[sl])
            ids[dest], vectors[dest] = bid[order], bvec[order]
            cursor += per
            del bid, bvec, blist
        # each list sorted by id: the layout depends on the set of vectors, not on block order
        for lst in range(ix.nlist):
            lo, hi = offsets[lst], offsets[lst + 1]
            if np.any(np.diff(ids[lo:hi]) < 0):
                o = np.argsort(ids[lo:hi], kind="stable")
                ids[lo:hi], vectors[lo:hi] = ids[lo:hi][o], vectors[lo:hi][o]
        ix.ids, ix.packed, ix.offsets = ids, PoseIndex.pack(vectors, offsets), offsets
        return ix
