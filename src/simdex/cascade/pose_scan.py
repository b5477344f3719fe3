"""Stage I's compiled survivor pass: compare, keep and re-score exactly in one loop (numba).

:meth:`simdex.cascade.pose_index.PoseIndex.search` multiplies a list's block with the queries
that probe it in one BLAS product (float32 scores ``S``). What follows the product is here, one
pass over ``S`` per query (:func:`scan_scores`):

- a vector is looked at only if its float32 score is within
  :data:`~simdex.cascade.pose_index.SCORE_EPS` of the k-th best *exact* score its query has
  found so far (until ``k`` are found, the k-th best float32 score of the query's first chunk,
  less ``2·SCORE_EPS``, the numpy path's threshold, is the floor);
- the vectors of a row that pass are re-scored exactly at once, from the block already in
  cache, side by side (float64 products of each float32 code and the query, summed over the
  dimensions in order, as :func:`~simdex.cascade.pose_index.exact_scores` sums them: the same
  bits; one vector's sum is a chain of 30 dependent adds, several run at once), and each is
  appended to its query's buffer unless ``k`` better ones are held;
- a full buffer (``3k``) keeps only what is at least its k-th best exact score (a selection,
  ``np.partition``), which raises the threshold; at the end each buffer is sorted by
  (exact score desc, sample id asc) and cut at ``k``.

A heap of the top ``k`` did the same with fewer entries but paid a sift of ``log2 k``
unpredictable branches per entry; a buffer pays an append, and a linear selection per ``2k``.

**Why the result is the same as the numpy path's.** A vector ``x`` of the final exact top
``k`` has exact score ``e_x ≥ E_k`` (the final k-th exact score), and ``E_k`` is at least the
k-th best exact score of any subset seen earlier. Its float32 score is within ``SCORE_EPS`` of
``e_x``, so it is never skipped, and no compaction drops it, so the buffer ends holding the top
``k`` of every probed vector by (exact score desc, id asc): what the numpy path returns.
"""

from __future__ import annotations

import numba
import numpy as np

BLOCK = 16
"""Columns of a score row tested together before any is looked at one by one."""


@numba.njit(nogil=True, boundscheck=False)
def _compact(bs: np.ndarray, bi: np.ndarray, cnt: int, k: int) -> tuple[int, float]:
    """Keep the entries of one query's buffer (``cnt`` used) that can still be in its top
    ``k``: those at least the k-th best exact score. Returns the count kept and that score.
    Should ties leave the buffer full, only the top ``k`` by (score desc, id asc) stay."""
    kth = np.partition(bs[:cnt], cnt - k)[cnt - k]
    w = 0
    for i in range(cnt):
        if bs[i] >= kth:
            bs[w], bi[w] = bs[i], bi[i]
            w += 1
    if w == len(bs):  # more ties at the k-th score than the buffer holds
        order = _ranked(bs, bi, w)[:k]
        s, d = bs[order], bi[order]
        bs[:k], bi[:k] = s, d
        w = k
    return w, kth


@numba.njit(nogil=True, boundscheck=False)
def _ranked(bs: np.ndarray, bi: np.ndarray, cnt: int) -> np.ndarray:
    """Positions of a buffer's ``cnt`` entries by (score desc, id asc)."""
    order = np.argsort(-bs[:cnt])
    i = 0
    while i < cnt:  # runs of equal scores (rare) by id
        e = i + 1
        while e < cnt and bs[order[e]] == bs[order[i]]:
            e += 1
        if e - i > 1:
            run = order[i:e].copy()
            order[i:e] = run[np.argsort(bi[run])]
        i = e
    return order


@numba.njit(nogil=True, boundscheck=False, cache=True)
def scan_scores(S: np.ndarray, qs: np.ndarray, VT: np.ndarray, q: np.ndarray, ids: np.ndarray,
                buf_s: np.ndarray, buf_id: np.ndarray, buf_n: np.ndarray, kth: np.ndarray,
                floor: np.ndarray, k: int, eps: float) -> int:
    """Fold one chunk's scores into the queries' buffers; returns the vectors re-scored.

    Parameters
    ----------
    S : float32 ``(m, n)``, the float32 scores of the chunk's ``n`` vectors for ``m`` queries
    qs : int64 ``(m,)``, the row of ``q`` (and of the buffers) each row of ``S`` belongs to
    VT : float32 ``(dim, n)``, the chunk's vectors (its codes, exactly as float32)
    q : float32 ``(a, dim)``, the queries;  ids : int64 ``(n,)``, the chunk's sample ids
    buf_s, buf_id : float64 and int64 ``(a, cap)``, each query's candidates so far (exact
        score, sample id), ``cap ≥ 2k``;  buf_n : int64 ``(a,)``, entries used
    kth : float64 ``(a,)``, each query's k-th best exact score found so far (−inf)
    floor : float64 ``(a,)``, a threshold known safe for each query (the k-th best float32
        score of its first chunk less ``2·eps``, or −inf)
    k : list length;  eps : the float32 error bound
    """
    m, n = S.shape
    dim = VT.shape[0]
    cap = buf_s.shape[1]
    scored = 0
    cols = np.empty(n, np.int64)
    ex = np.empty(n)
    for r in range(m):
        j = qs[r]
        bs, bi = buf_s[j], buf_id[j]
        cnt = buf_n[j]
        thr = max(floor[j], kth[j] - eps)
        # the row's survivors under its threshold at the start of the row (a lower one than
        # it may reach by the end: it keeps more, never fewer)
        t32 = np.float32(thr - 2.5e-7)  # ≤ thr: |thr| ≤ 2 + eps, half a float32 ulp ≤ 1.2e-7
        nc = 0
        for c0 in range(0, n, BLOCK):
            c1 = min(c0 + BLOCK, n)
            hits = 0
            for c in range(c0, c1):  # branch-free (it vectorises): most blocks hold none
                hits += S[r, c] >= t32
            if hits == 0:
                continue
            for c in range(c0, c1):  # branch-free too: a survivor's place is kept
                cols[nc] = c
                nc += S[r, c] >= thr
        # their exact scores, summed as exact_scores sums them (dimension 0 first); the
        # survivors side by side, so their sums do not wait on one another
        qj = q[j]
        for i in range(nc):
            ex[i] = np.float64(VT[0, cols[i]]) * np.float64(qj[0])
        for d in range(1, dim):
            qd = np.float64(qj[d])
            for i in range(nc):
                ex[i] += np.float64(VT[d, cols[i]]) * qd
        scored += nc
        for i in range(nc):
            e = ex[i]
            if e < kth[j]:  # k better ones are held already
                continue
            if cnt == cap:
                cnt, t = _compact(bs, bi, cnt, k)
                kth[j] = max(kth[j], t)
                if e < kth[j]:
                    continue
            bs[cnt], bi[cnt] = e, ids[cols[i]]
            cnt += 1
        buf_n[j] = cnt
    return scored


@numba.njit(nogil=True, boundscheck=False, cache=True)
def _finish(buf_s: np.ndarray, buf_id: np.ndarray, buf_n: np.ndarray, ids: np.ndarray,
            score: np.ndarray) -> None:
    k = ids.shape[1]
    for j in range(len(buf_n)):
        cnt = buf_n[j]
        if cnt > k:  # only what can be in the top k is sorted
            cnt = _compact(buf_s[j], buf_id[j], cnt, k)[0]
        order = _ranked(buf_s[j], buf_id[j], cnt)[:k]
        for i in range(len(order)):
            ids[j, i], score[j, i] = buf_id[j, order[i]], buf_s[j, order[i]]


def new_buffers(a: int, k: int, cap: int | None = None) -> tuple[np.ndarray, ...]:
    """Empty state for ``a`` queries: buffers ``(a, cap)`` of scores and ids (``cap``, default
    ``3k``, at least ``2k``), counts ``(a,)``, k-th scores and floors ``(a,)`` −inf."""
    cap = max(2 * k, cap or 3 * k, 1)
    return (np.full((a, cap), -np.inf), np.zeros((a, cap), np.int64), np.zeros(a, np.int64),
            np.full(a, -np.inf), np.full(a, -np.inf))


def finish(buf_s: np.ndarray, buf_id: np.ndarray, buf_n: np.ndarray, k: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """The buffers as lists: ids int64 ``(a, k)`` (−1 pads) and scores float64 ``(a, k)``
    (−inf pads), each row by (score desc, id asc)."""
    ids = np.full((len(buf_n), k), -1, np.int64)
    score = np.full((len(buf_n), k), -np.inf)
    _finish(buf_s, buf_id, buf_n, ids, score)
    return ids, score
