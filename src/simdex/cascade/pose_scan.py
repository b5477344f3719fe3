"""Stage I's compiled survivor pass: compare, keep and re-score exactly in one loop (numba).

:meth:`simdex.cascade.pose_index.PoseIndex.search` multiplies a list's block with the queries
that probe it in one BLAS product (float32 scores ``S``). What follows the product is here, one
pass over ``S`` per query (:func:`scan_scores`):

- each query holds its exact top ``k`` so far in a heap (exact float64 score, sample id),
  whose worst entry sets its threshold: a vector is looked at only if its float32 score is
  within :data:`~simdex.cascade.pose_index.SCORE_EPS` of that worst exact score. Before the
  heap is full, the k-th best float32 score of the query's first chunk, less
  ``2·SCORE_EPS`` (the numpy path's threshold), is the floor, so the first list re-scores about
  ``k`` vectors, not the ``k·(1 + ln(n/k))`` a heap filling from −inf would;
- a vector that passes is re-scored exactly at once (float64 products of its float32 code and
  the query, summed over the dimensions in order, as
  :func:`~simdex.cascade.pose_index.exact_scores` sums them: the same bits) and enters the heap
  if it beats the worst entry by (score desc, sample id asc).

**Why the result is the same as the numpy path's.** A vector ``x`` of the final exact top
``k`` has exact score ``e_x ≥ E_k`` (the final k-th exact score), and ``E_k`` is at least the
heap's worst exact score at any earlier time. Its float32 score is within ``SCORE_EPS`` of
``e_x``, so it is never skipped, and the heap ends holding exactly the top ``k`` of every
probed vector by (exact score desc, id asc): what the numpy path returns. The threshold is
tighter than the numpy path's (the k-th best *exact* score held, one ``SCORE_EPS`` below it,
raised after every vector that enters; the numpy path uses the k-th best float32 score of the
first list, two ``SCORE_EPS`` below, raised only at compactions), the survivors are never held,
sorted or gathered again, and the vectors are re-scored from the block already in cache.
"""

from __future__ import annotations

import numba
import numpy as np

BLOCK = 64
"""Columns of a score row tested together before any is looked at one by one."""
NO_ID = np.iinfo(np.int64).max
"""Sample id of an empty heap slot: after every real id in the (score desc, id asc) order."""


@numba.njit(nogil=True, boundscheck=False, inline="always")
def _worse(s1: float, i1: int, s2: float, i2: int) -> bool:
    """Whether (score ``s1``, id ``i1``) comes after (``s2``, ``i2``) by (score desc, id asc)."""
    return s1 < s2 or (s1 == s2 and i1 > i2)


@numba.njit(nogil=True, boundscheck=False, inline="always")
def _push(hs: np.ndarray, hi: np.ndarray, cnt: int, s: float, sid: int) -> None:
    """Insert (s, sid) into the heap ``hs, hi`` of ``cnt`` entries (worst at the root)."""
    i = cnt
    while i > 0:
        p = (i - 1) // 2
        if _worse(s, sid, hs[p], hi[p]):
            hs[i], hi[i] = hs[p], hi[p]
            i = p
        else:
            break
    hs[i], hi[i] = s, sid


@numba.njit(nogil=True, boundscheck=False, inline="always")
def _replace_root(hs: np.ndarray, hi: np.ndarray, k: int, s: float, sid: int) -> None:
    """Drop the heap's worst entry (the root) for (s, sid), a better one."""
    i = 0
    while True:
        c = 2 * i + 1
        if c >= k:
            break
        if c + 1 < k and _worse(hs[c + 1], hi[c + 1], hs[c], hi[c]):
            c += 1
        if _worse(hs[c], hi[c], s, sid):
            hs[i], hi[i] = hs[c], hi[c]
            i = c
        else:
            break
    hs[i], hi[i] = s, sid


@numba.njit(nogil=True, boundscheck=False, cache=True)
def scan_scores(S: np.ndarray, qs: np.ndarray, VT: np.ndarray, q: np.ndarray, ids: np.ndarray,
                heap_s: np.ndarray, heap_id: np.ndarray, heap_n: np.ndarray, floor: np.ndarray,
                eps: float) -> int:
    """Fold one chunk's scores into the queries' heaps; returns the vectors re-scored.

    Parameters
    ----------
    S : float32 ``(m, n)``, the float32 scores of the chunk's ``n`` vectors for ``m`` queries
    qs : int64 ``(m,)``, the row of ``q`` (and of the heaps) each row of ``S`` belongs to
    VT : float32 ``(dim, n)``, the chunk's vectors (its codes, exactly as float32)
    q : float32 ``(a, dim)``, the queries;  ids : int64 ``(n,)``, the chunk's sample ids
    heap_s, heap_id : float64 and int64 ``(a, k)``, each query's exact top k so far, a heap
        with the worst entry first (:data:`NO_ID` and −inf in unused slots)
    heap_n : int64 ``(a,)``, entries in each heap
    floor : float64 ``(a,)``, a threshold known safe for each query before its heap is full
        (the k-th best float32 score of its first chunk less ``2·eps``, or −inf)
    eps : the float32 error bound
    """
    m, n = S.shape
    dim = VT.shape[0]
    k = heap_s.shape[1]
    scored = 0
    for r in range(m):
        j = qs[r]
        hs, hi = heap_s[j], heap_id[j]
        cnt = heap_n[j]
        thr = max(floor[j], hs[0] - eps) if cnt == k else floor[j]
        for c0 in range(0, n, BLOCK):
            c1 = min(c0 + BLOCK, n)
            # a branch-free count over the block first (it vectorises): most blocks hold no
            # survivor. Its float32 threshold is at most thr (|thr| ≤ 2 + eps, so half a
            # float32 ulp is ≤ 1.2e-7): it skips nothing the exact test below keeps
            t32 = np.float32(thr - 2.5e-7)
            hits = 0
            for c in range(c0, c1):
                hits += S[r, c] >= t32
            if hits == 0:
                continue
            for c in range(c0, c1):
                if S[r, c] < thr:
                    continue
                # the exact score, summed as exact_scores sums it (dimension 0 first)
                e = np.float64(VT[0, c]) * np.float64(q[j, 0])
                for d in range(1, dim):
                    e += np.float64(VT[d, c]) * np.float64(q[j, d])
                scored += 1
                sid = ids[c]
                if cnt < k:
                    _push(hs, hi, cnt, e, sid)
                    cnt += 1
                    if cnt == k:
                        thr = max(thr, hs[0] - eps)
                elif _worse(hs[0], hi[0], e, sid):
                    _replace_root(hs, hi, k, e, sid)
                    thr = max(thr, hs[0] - eps)
        heap_n[j] = cnt
    return scored


def new_heaps(a: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Empty heaps for ``a`` queries: scores ``(a, k)`` −inf, ids ``(a, k)`` :data:`NO_ID`,
    counts ``(a,)`` 0, and floors ``(a,)`` −inf."""
    return (np.full((a, k), -np.inf), np.full((a, k), NO_ID, np.int64), np.zeros(a, np.int64),
            np.full(a, -np.inf))


def sorted_heaps(heap_s: np.ndarray, heap_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The heaps as lists: ids int64 ``(a, k)`` (−1 pads) and scores float64 ``(a, k)``
    (−inf pads), each row by (score desc, id asc)."""
    order = np.lexsort((heap_id, -heap_s), axis=1)
    ids = np.take_along_axis(heap_id, order, axis=1)
    score = np.take_along_axis(heap_s, order, axis=1)
    ids[ids == NO_ID] = -1
    return ids, score
