"""Stage II of the cascade, ranking (SiMDex §3.2): fine-grained motion similarity.

For a sample starting at frame ``t`` and each hand ``H``, over the 30-step future:

- translation-speed waveform ``v_tr ∈ R^30``: ``v_tr[k] = ‖R_{t+k}ᵀ(o_{t+k+1} − o_{t+k})‖``
  (m per frame), the norm of the delta's translation, ``k = 0 … 29``;
- rotation-speed waveform ``v_rot ∈ R^30``: the norm of the delta's rotation vector (rad/frame);
- finger trajectory ``F_fg ∈ R^{30×15}``: the wrist-local fingertips ``p_H`` of frames
  ``t … t+29``; with ``normalize_fingers`` (the default) divided by ``‖p_H(t)‖``, the norm of
  the window's initial fingertip state. That is the scale recall's l2-normalised descriptor
  already ignores: a robot hand 1.3× the size of a human's would otherwise be far from every
  human hand whatever it does (measured on the G1 + Inspire data, ``docs/benchmarks.md``);
  with ``finger_motion`` less its first frame, ``p_H(t+k) − p_H(t)``: how the fingers move,
  not the grip they hold (Stage I has matched the initial state already);
- wrist trajectory ``F_ee ∈ R^{31×3}``: wrist positions ``t … t+30`` in the wrist frame of ``t``,
  ``R_tᵀ(o_{t+k} − o_t)`` (equal to integrating the deltas).

The distance of a component between an anchor and a candidate is the Euclidean (Frobenius) norm
of their difference, summed over the hands valid in the anchor; a candidate whose hand is
invalid where the anchor's is valid gets ``+inf`` on every component. Each component ranks an
anchor's candidates (1 = closest; ties by the candidate's Stage I order), and the fused score is
the rank sum ``r = r_tr + r_rot + r_fg + r_ee`` (lower is better; ties by Stage I order).
:func:`dedup_by_episode` then keeps the best-ranked sample of each source episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from simdex.io import thread_map
from simdex.layout import HORIZON, WINDOW, delta_slice, finger_columns, tips_slice
from simdex.store import LEFT, RIGHT, Store

COMPONENTS = ("tr", "rot", "fg", "ee")
SIZES = (HORIZON, HORIZON, HORIZON * 15, WINDOW * 3)  # 30, 30, 450, 93
BOUNDS = np.cumsum((0,) + SIZES)[:-1]
FEATURE_DIM = int(sum(SIZES))  # 603 per hand


@dataclass
class MotionFeatures:
    """Stage II features of ``k`` samples.

    Attributes
    ----------
    flat : float32 (k, 2, 603)
        Per hand (left, right) the four components flattened and concatenated in the order
        of :data:`COMPONENTS`: tr (30), rot (30), fg (30 × 15), ee (31 × 3).
    valid : uint8 (k,) validity bits of the whole window
    available : bool (k,) or None; False where a sample cannot be played at the requested
        time scale (its stretched window leaves the episode or a valid stretch)
    """

    flat: np.ndarray
    valid: np.ndarray
    available: np.ndarray | None = None

    def component(self, name: str) -> np.ndarray:
        """One component ``(k, 2, size)``."""
        c = COMPONENTS.index(name)
        return self.flat[..., BOUNDS[c]:BOUNDS[c] + SIZES[c]]


def motion_features(store: Store, samples: np.ndarray, normalize_fingers: bool = True,
                    block: int = 8192, threads: int = 1, fingers: np.ndarray | None = None,
                    time_scale: float = 1.0, finger_motion: bool = False) -> MotionFeatures:
    """Features of pool or robot samples ``(k,)`` — the same code for both sides.

    ``fingers`` (2, 5) bool compares only the fingertips a hand has (the others zeroed on
    both sides, the normalisation over those kept). ``time_scale`` r > 1 plays the sample's
    motion r times faster: its 31 frames are taken at ``t + r·k`` (interpolated), so a slow
    robot demonstration is compared at a human's pace (``MineConfig.time_scales``).
    """
    samples = np.asarray(samples, dtype=np.int64)
    flat = np.empty((len(samples), 2, FEATURE_DIM), np.float32)
    cols = finger_columns(fingers)
    available = None if time_scale == 1.0 else np.ones(len(samples), bool)

    def fill(i: int) -> None:
        part = samples[i:i + block]
        if time_scale == 1.0:
            flat[i:i + block] = _flat(store, part, normalize_fingers, cols, finger_motion)
        else:
            flat[i:i + block], available[i:i + block] = _flat_scaled(
                store, part, normalize_fingers, cols, time_scale, finger_motion)

    thread_map(fill, range(0, len(samples), block), threads)
    return MotionFeatures(flat, np.asarray(store.sample_valid[samples]), available)


def _norm3(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over a last axis of size 3 (much cheaper than ``np.linalg.norm``)."""
    return np.sqrt(x[..., 0] ** 2 + x[..., 1] ** 2 + x[..., 2] ** 2)


def _fingers(fg: np.ndarray, normalize: bool, cols: np.ndarray | None, h: int,
             motion: bool = False) -> np.ndarray:
    """Finger trajectory ``(k, 30, 15)``: absent fingers zeroed, divided by the initial norm;
    with ``motion`` less the first frame."""
    if cols is not None:
        fg = fg * cols[h]
    if normalize:
        scale = np.sqrt((fg[:, 0] ** 2).sum(axis=1))
        fg = fg / np.maximum(scale, 1e-6)[:, None, None]
    if motion:
        fg = fg - fg[:, :1]
    return fg


def _flat(store: Store, samples: np.ndarray, normalize_fingers: bool,
          cols: np.ndarray | None = None, finger_motion: bool = False) -> np.ndarray:
    w = store.windows(samples)  # (k, 31, 42)
    start = store.sample_start[samples]
    k = len(samples)
    out = np.empty((k, 2, FEATURE_DIM), np.float32)
    rows = start[:, None] + np.arange(WINDOW)
    pos = np.asarray(store.wrist[rows][..., :3], dtype=np.float32)  # (k, 31, 2, 3)
    rel = pos - pos[:, :1]
    R0 = store.wrist_pose(start)[..., :3]                             # (k, 2, 3, 3)
    for h in range(2):
        d = w[:, :HORIZON, delta_slice(h)]
        out[:, h, BOUNDS[0]:BOUNDS[1]] = _norm3(d[..., :3])
        out[:, h, BOUNDS[1]:BOUNDS[2]] = _norm3(d[..., 3:])
        fg = _fingers(w[:, :HORIZON, tips_slice(h)], normalize_fingers, cols, h, finger_motion)
        out[:, h, BOUNDS[2]:BOUNDS[3]] = fg.reshape(k, -1)
        out[:, h, BOUNDS[3]:] = (rel[:, :, h] @ R0[:, h]).reshape(k, -1)  # R_tᵀ (o − o_t)
    return out


def _flat_scaled(store: Store, samples: np.ndarray, normalize_fingers: bool,
                 cols: np.ndarray | None, rate: float, finger_motion: bool = False
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_flat` of windows played ``rate`` times faster, and which samples can be.

    The wrist path over the ``ceil(30·rate) + 1`` source frames is integrated from the stored
    deltas (in the frame of ``t``), then read at ``t + rate·k``: positions and fingertips
    linearly, orientations along the geodesic between the two frames around.
    """
    from simdex.representation import integrate_deltas, rotvec, rotvec_to_matrix

    k = len(samples)
    span = int(np.ceil(HORIZON * rate))
    start = np.asarray(store.sample_start[samples], np.int64)
    ep = np.asarray(store.sample_episode[samples])
    last = store.column("first_frame")[ep] + store.column("n_frames")[ep] - 1
    ok = start + span <= last
    start_c = np.where(ok, start, 0)
    rows = np.minimum(start_c[:, None] + np.arange(span + 1), len(store.action) - 1)
    a = np.asarray(store.action[rows], np.float32)                      # (k, span+1, 42)
    v = np.asarray(store.valid[rows])
    tq = rate * np.arange(WINDOW)
    lo = np.minimum(np.floor(tq).astype(np.int64), span - 1)
    f = (tq - lo).astype(np.float64)[None, :, None]
    out = np.zeros((k, 2, FEATURE_DIM), np.float32)
    sv = np.asarray(store.sample_valid[samples])
    for h, bit in enumerate((LEFT, RIGHT)):
        need = (sv & bit) > 0
        ok &= ~need | ((v & bit) > 0).all(axis=1)
        pos, rot = integrate_deltas(a[:, :span, delta_slice(h)])        # (k, span+1, …)
        p = (1 - f) * pos[:, lo] + f * pos[:, lo + 1]                   # (k, 31, 3)
        step = rotvec(np.swapaxes(rot[:, lo], -1, -2) @ rot[:, lo + 1])  # (k, 31, 3)
        R = rot[:, lo] @ rotvec_to_matrix(step * f)
        Rt = np.swapaxes(R[:, :-1], -1, -2)
        d_tr = np.einsum("kjab,kjb->kja", Rt, p[:, 1:] - p[:, :-1])
        d_rot = rotvec(Rt @ R[:, 1:])
        tips = a[:, :, tips_slice(h)].astype(np.float64)
        fg = (1 - f) * tips[:, lo] + f * tips[:, lo + 1]
        out[:, h, BOUNDS[0]:BOUNDS[1]] = _norm3(d_tr)
        out[:, h, BOUNDS[1]:BOUNDS[2]] = _norm3(d_rot)
        out[:, h, BOUNDS[2]:BOUNDS[3]] = _fingers(fg[:, :HORIZON], normalize_fingers, cols,
                                                  h, finger_motion).reshape(k, -1)
        out[:, h, BOUNDS[3]:] = p.reshape(k, -1)  # already in the wrist frame of t
    return out, ok


_B1, _B2, _B3 = (int(b) for b in BOUNDS[1:])  # constants of the compiled loop below


@numba.njit(nogil=True, boundscheck=False, inline="always",
            fastmath={"reassoc", "contract", "nsz", "arcp"})
def _segment(row: np.ndarray, a: np.ndarray, lo: int, hi: int) -> np.float32:
    """``sum((row[lo:hi] - a[lo:hi])²)`` in float32; inlined with constant bounds."""
    s = np.float32(0.0)
    for j in range(lo, hi):
        d = row[j] - a[j]
        s += d * d
    return s


@numba.njit(nogil=True, boundscheck=False, cache=True,
            fastmath={"reassoc", "contract", "nsz", "arcp"})
def _squared_distances(flat: np.ndarray, h: int, rows: np.ndarray, a: np.ndarray
                       ) -> np.ndarray:
    """Per component, the squared distance ``(k, 4)`` float32 of hand ``h`` of the candidate
    rows ``flat[rows, h]`` (``flat (u, 2, FEATURE_DIM)``) to an anchor's ``a (FEATURE_DIM,)``.

    One pass over each candidate's row, with no copy. numpy needed four (the gathered copy,
    the difference, the square, the segment sums): 1.1 ms for 1,500 candidates against
    0.25 ms here. The segment bounds are compile-time constants, so each sum is vectorised
    (a reassociated float32 sum: it differs from a sequential one in the last bits).
    """
    out = np.empty((len(rows), 4), np.float32)
    for r in range(len(rows)):
        row = flat[rows[r], h]
        out[r, 0] = _segment(row, a, 0, _B1)
        out[r, 1] = _segment(row, a, _B1, _B2)
        out[r, 2] = _segment(row, a, _B2, _B3)
        out[r, 3] = _segment(row, a, _B3, FEATURE_DIM)
    return out


def component_distances(anchor: MotionFeatures, i: int, cand: MotionFeatures,
                        rows: np.ndarray | None = None, relative: bool = False) -> np.ndarray:
    """Distances ``(4, k)`` (tr, rot, fg, ee) from anchor ``i`` to candidates.

    ``rows`` selects the candidates among ``cand``'s samples (default: all of them).
    ``relative`` divides each hand's component distance by ``‖a‖ + ‖x‖`` (in [0, 1]): a still
    window, near the origin of the speed and wrist-path components, is then no longer close
    to every slow anchor (it sits at 1, the far end); ``MineConfig.relative_distances``.
    """
    valid = cand.valid if rows is None else cand.valid[rows]
    dist = np.zeros((4, len(valid)), dtype=np.float64)
    idx = np.arange(len(valid)) if rows is None else np.asarray(rows, np.int64)
    for h, bit in enumerate((LEFT, RIGHT)):
        if not anchor.valid[i] & bit:
            continue  # a hand invalid in the anchor does not vote
        sq = _squared_distances(cand.flat, h, idx, anchor.flat[i, h])
        d = np.sqrt(sq.T)  # float32, as Stage II has always ranked
        if relative:
            zero = np.zeros(FEATURE_DIM, np.float32)
            nx = np.sqrt(_squared_distances(cand.flat, h, idx, zero).T.astype(np.float64))
            na = np.sqrt(_squared_distances(anchor.flat[i:i + 1], h, np.zeros(1, np.int64),
                                            zero).T.astype(np.float64))
            d = d / np.maximum(na + nx, 1e-9)
        miss = (valid & bit) == 0
        dist += np.where(miss[None], np.inf, d)
    return dist


def distinct_candidates(cand_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sorted distinct ids ``uniq (u,)`` of Stage I lists ``cand_ids (a, K)`` (−1 pads) and
    each entry's row in them, int64 ``(a, K)`` (−1 on the pads).

    Neighbouring anchors share most candidates, so their features are computed once per
    distinct sample (:func:`motion_features` of ``uniq``). The rows come from ``np.unique``'s
    inverse: a search of ``uniq`` per anchor took 3x as long (75-87 against 24-29 ms for 512
    anchors x 1,000).
    """
    real = cand_ids >= 0
    uniq, inv = np.unique(cand_ids[real], return_inverse=True)
    rows = np.full(cand_ids.shape, -1, np.int64)
    rows[real] = inv
    return uniq, rows


def candidate_distances(anchor: MotionFeatures, cand_ids: np.ndarray, rows: np.ndarray,
                        feats: MotionFeatures, threads: int = 1, relative: bool = False
                        ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stage II distances for a batch of anchors.

    Parameters
    ----------
    anchor : features of the ``a`` anchors
    cand_ids : int (a, K) Stage I candidates per anchor, best first (−1 pads)
    rows : int (a, K) each candidate's row in ``feats`` (:func:`distinct_candidates`)
    feats : features of the distinct candidates
    threads : anchors scored in parallel (numpy releases the GIL in the array work)
    relative : :func:`component_distances`' ``relative``

    Returns
    -------
    per anchor ``(pos, dist)``: positions in its Stage I list of the real candidates, and the
    component distances (4, k); all ``+inf`` where the anchor is not ``available``.
    """
    def one(i: int):
        pos = np.flatnonzero(cand_ids[i] >= 0)
        if anchor.available is not None and not anchor.available[i]:
            return pos, np.full((4, len(pos)), np.inf)
        return pos, component_distances(anchor, i, feats, rows[i][pos], relative)

    return thread_map(one, range(len(cand_ids)), threads)


def best_time_scale(dists: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse one anchor's distances at several time scales: every (candidate, scale) pair is
    ranked in one list per component, and each candidate keeps its best pair.

    Parameters
    ----------
    dists : per time scale, float (4, k) distances (candidates in Stage I order)

    Returns
    -------
    ranks : int64 (4, k) the kept pairs' component ranks;  rank_sum : int64 (k,);
    scale : int64 (k,) index of the kept time scale (ties: the earlier scale)

    With one time scale this is :func:`fused_ranks` exactly.
    """
    if len(dists) == 1:
        ranks, rsum = fused_ranks(dists[0])
        return ranks, rsum, np.zeros(len(rsum), np.int64)
    k = dists[0].shape[1]
    # pairs ordered candidate-major, so ties between pairs keep Stage I order, then scale order
    joint = np.stack(dists, axis=2).reshape(4, k * len(dists))
    ranks, rsum = fused_ranks(joint)
    rsum = rsum.reshape(k, len(dists))
    scale = np.argmin(rsum, axis=1)
    pick = np.arange(k) * len(dists) + scale
    return ranks[:, pick], rsum[np.arange(k), scale], scale


def fused_ranks(dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-component ranks and their sum.

    Parameters
    ----------
    dist : float (4, k) distances, candidates in Stage I order (that order breaks ties)

    Returns
    -------
    ranks : int64 (4, k), 1-based;  rank_sum : int64 (k,)
    """
    k = dist.shape[1]
    ranks = np.empty(dist.shape, dtype=np.int64)
    for c in range(len(dist)):
        order = np.argsort(dist[c], kind="stable")  # a stable sort: ties keep Stage I order
        ranks[c, order] = np.arange(1, k + 1)
    return ranks, ranks.sum(axis=0)


def stable_argsort(x: np.ndarray) -> np.ndarray:
    """``np.argsort(x, axis=-1, kind="stable")`` (ties in index order) of float ``x (..., n)``,
    made faster: one unstable sort of every row (numpy's vectorised quicksort), its ``+inf``
    entries then put in index order, and the stable sort only for rows that hold another tie
    (equal values, or a NaN).

    A row whose only ties are ``+inf`` has one order once those are in index order, so the
    result is the stable sort's. Stage II ranks ~1,000 candidates per component and anchor;
    on the 32M benchmark every row holds ``+inf`` (pads of a short Stage I list, candidates
    without a hand the anchor has: 15-17 % of the entries), and 1-2 % of rows another tie.
    There, 512 anchors x 4 components x 1,000: 73 against 115-118 ms, the same orders.
    """
    x = np.asarray(x)
    n = x.shape[-1]
    order = np.argsort(x, axis=-1)
    if n < 2:
        return order
    flat_x, flat_order = x.reshape(-1, n), order.reshape(-1, n)
    v = np.take_along_axis(flat_x, flat_order, axis=-1)      # sorted; NaNs last
    tail = np.isposinf(v)
    # +inf entries, in index order, fill the places where the sort put them (both row-major)
    flat_order[tail] = np.nonzero(np.isposinf(flat_x))[1]
    other = ((v[:, 1:] == v[:, :-1]) & ~tail[:, 1:]).any(axis=1) | np.isnan(v[:, -1])
    rows = np.flatnonzero(other)
    if len(rows):
        flat_order[rows] = np.argsort(flat_x[rows], axis=-1, kind="stable")
    return order


def batch_ranks(per_scale: list[list[tuple[np.ndarray, np.ndarray]]], width: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`best_time_scale` for a batch of anchors at once (row-wise sorts, no loop per
    anchor over the sorts), with the same results.

    Parameters
    ----------
    per_scale : per time scale, per anchor ``(pos, dist (4, k))``
        (:func:`candidate_distances`); ``pos`` must be ``arange(k)``: Stage I lists are
        prefixes, −1 pads at the end
    width : ``K``, the length of the padded Stage I lists

    Returns
    -------
    n : int64 (a,) real candidates per anchor;  ranks : int64 (a, 4, K);
    rank_sum : int64 (a, K), a large value on the pads;  scale : int64 (a, K)
    """
    a, S = len(per_scale[0]), len(per_scale)
    n = np.array([len(p) for p, _ in per_scale[0]], np.int64)
    # pairs candidate-major, as best_time_scale orders them; the pads (all +inf) sort after
    # every real pair, so a real pair's rank is the one its anchor alone gives it
    joint = np.full((a, 4, width, S), np.inf)
    for i in range(a):
        pos = per_scale[0][i][0]
        if len(pos) and (pos[-1] != len(pos) - 1):
            raise ValueError("Stage I lists must be prefixes (−1 pads at the end)")
        for s in range(S):
            joint[i, :, :n[i], s] = per_scale[s][i][1]
    joint = joint.reshape(a, 4, width * S)
    order = stable_argsort(joint)
    pair_rank = np.empty(order.shape, np.int64)
    np.put_along_axis(pair_rank, order, np.arange(1, width * S + 1), axis=2)
    pair_rank = pair_rank.reshape(a, 4, width, S)
    pair_sum = pair_rank.sum(axis=1)                                   # (a, K, S)
    scale = np.argmin(pair_sum, axis=2)                                # ties: earlier scale
    rsum = np.take_along_axis(pair_sum, scale[..., None], axis=2)[..., 0]
    ranks = np.take_along_axis(pair_rank, scale[:, None, :, None], axis=3)[..., 0]
    rsum[np.arange(width) >= n[:, None]] = np.iinfo(np.int64).max // 2
    return n, ranks, rsum, scale


def batch_dedup(order: np.ndarray, episodes: np.ndarray, n: np.ndarray, keep: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dedup_by_episode` of every row at once.

    Parameters
    ----------
    order : int (a, K) candidate positions per row, best first (the first ``n`` are real)
    episodes : int (a, K) source episode per candidate position
    n : int (a,) real candidates per row

    Returns
    -------
    rows, cols : int64 (m,) the kept entries of ``order`` (``order[rows, cols]``), row by
    row, best first; at most ``keep`` per row
    place : int64 (m,) each kept entry's 1-based place among its row's kept entries
    """
    a, K = order.shape
    ep = np.take_along_axis(np.asarray(episodes, np.int64), order, axis=1)
    real = np.arange(K) < n[:, None]
    # first occurrence of each (row, episode) in row order: a stable sort by that pair
    key = (np.arange(a)[:, None] * (int(ep.max(initial=0)) + 1) + ep).ravel()
    srt = np.argsort(key, kind="stable")
    first = np.ones(len(srt), bool)
    first[1:] = key[srt[1:]] != key[srt[:-1]]
    is_first = np.empty(len(srt), bool)
    is_first[srt] = first
    is_first = is_first.reshape(a, K) & real
    kept = is_first & (np.cumsum(is_first, axis=1) <= keep)
    rows, cols = np.nonzero(kept)
    place = np.arange(len(rows)) - np.searchsorted(rows, np.arange(a))[rows] + 1
    return rows, cols, place


def stage2_order(rank_sum: np.ndarray) -> np.ndarray:
    """Candidate order by fused score, ties by Stage I order (deterministic)."""
    return np.lexsort((np.arange(len(rank_sum)), rank_sum))


def dedup_by_episode(order: np.ndarray, episodes: np.ndarray, keep: int) -> np.ndarray:
    """The first ``keep`` entries of ``order`` whose source episode has not been seen.

    Parameters
    ----------
    order : int (k,) candidate positions, best first
    episodes : int (k,) source episode of each candidate position
    """
    _, first = np.unique(episodes[order], return_index=True)
    return order[np.sort(first)][:keep]


HUB_METHODS = ("none", "csls", "mp")
"""Hub corrections of Stage II's component distances (:class:`HubScale`, ``MineConfig.hub``)."""


def hub_entries(cand_ids: np.ndarray, per_scale: list[list[tuple[np.ndarray, np.ndarray]]]
                ) -> tuple[np.ndarray, np.ndarray]:
    """Every finite (anchor, candidate) pair of a batch as ``(sample (m,), dist (m, 4))``:
    each component's distance at the anchor's best time scale for it.

    Parameters
    ----------
    cand_ids : int (a, K) Stage I lists; per_scale : :func:`candidate_distances`' result per
        time scale
    """
    ids, dist = [], []
    for i, (pos, _) in enumerate(per_scale[0]):
        d = np.min(np.stack([ps[i][1] for ps in per_scale]), axis=0)   # (4, k)
        ok = np.isfinite(d).all(axis=0)
        ids.append(cand_ids[i][pos][ok])
        dist.append(d[:, ok].T)
    if not ids:
        return np.zeros(0, np.int64), np.zeros((0, 4))
    return np.concatenate(ids).astype(np.int64), np.concatenate(dist)


@dataclass
class HubScale:
    """Per pool sample and component, how close it sits to the anchors in general; Stage II
    ranks what is left of a distance once that is taken out.

    - ``"csls"`` (cross-domain similarity local scaling, Lample et al. 2018, as distances):
      ``d' = 2 d(a, x) − r(x)``, ``r(x)`` the mean distance of ``x`` to its ``k`` nearest
      anchors. A window close to every anchor (a hub) has a small ``r``, so only the anchors
      closer to it than its usual neighbours keep it high. The anchor's own term, ``r(a)``
      over its ``k`` nearest candidates, is one constant per anchor: it cannot change the
      anchor's list, so it is left out.
    - ``"mp"`` (mutual proximity, Schnitzer et al. 2012, its Gaussian form): ``d' = (d(a, x)
      − μ(x)) / σ(x)`` over the anchors whose Stage I list holds ``x``: where this anchor
      stands among the anchors that ``x`` is compared with.

    A sample met by fewer than ``k`` anchors gets the median ``loc``/``spread`` of those
    that were (too few pairs to tell it from a hub).

    Attributes
    ----------
    samples : int64 (u,) sorted pool sample ids with their own statistics
    loc, spread : float64 (u, 4); fallback_loc, fallback_spread : float64 (4,)
    """

    method: str
    k: int
    samples: np.ndarray
    loc: np.ndarray
    spread: np.ndarray
    fallback_loc: np.ndarray
    fallback_spread: np.ndarray

    @classmethod
    def fit(cls, sample: np.ndarray, dist: np.ndarray, method: str, k: int) -> HubScale:
        """From the pairs of :func:`hub_entries` (every probed anchor's): ``sample (m,)``,
        ``dist (m, 4)``. Deterministic (sorts only)."""
        if method not in HUB_METHODS[1:]:
            raise ValueError(f"hub method must be one of {HUB_METHODS[1:]}, not {method!r}")
        sample = np.asarray(sample, np.int64)
        uniq, inv, count = np.unique(sample, return_inverse=True, return_counts=True)
        loc = np.zeros((len(uniq), 4))
        spread = np.ones((len(uniq), 4))
        for c in range(4):
            d = dist[:, c]
            if method == "csls":
                o = np.lexsort((d, inv))                      # by sample, nearest first
                g = inv[o]
                place = np.arange(len(o)) - np.searchsorted(g, g, side="left")
                near = place < k
                loc[:, c] = np.bincount(g[near], d[o][near], len(uniq)) / np.maximum(
                    np.minimum(count, k), 1)
            else:
                mu = np.bincount(inv, d, len(uniq)) / np.maximum(count, 1)
                var = np.bincount(inv, (d - mu[inv]) ** 2, len(uniq)) / np.maximum(count, 1)
                loc[:, c], spread[:, c] = mu, np.sqrt(var)
        enough = count >= k
        if enough.any():
            f_loc, f_spread = np.median(loc[enough], axis=0), np.median(spread[enough], axis=0)
        else:
            f_loc, f_spread = np.zeros(4), np.ones(4)
        # a spread near 0 (a sample all its anchors see alike) would blow its ratios up
        spread = np.maximum(spread, 0.1 * f_spread + 1e-9)
        keep = enough
        return cls(method, int(k), uniq[keep], loc[keep], spread[keep], f_loc,
                   np.maximum(f_spread, 1e-9))

    def correct(self, ids: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """Corrected distances ``(4, k)`` of candidates ``ids (k,)`` at ``dist (4, k)``
        (``+inf`` stays ``+inf``)."""
        ids = np.asarray(ids, np.int64)
        j = np.minimum(np.searchsorted(self.samples, ids), max(len(self.samples) - 1, 0))
        own = (self.samples[j] == ids) if len(self.samples) else np.zeros(len(ids), bool)
        loc = np.where(own[:, None], self.loc[j] if len(self.samples) else 0.0,
                       self.fallback_loc).T
        if self.method == "csls":
            return 2.0 * dist - loc
        spread = np.where(own[:, None], self.spread[j] if len(self.samples) else 1.0,
                          self.fallback_spread).T
        return (dist - loc) / spread

    def save(self, path) -> None:
        import io

        from simdex.io import atomic_write_bytes

        buf = io.BytesIO()
        np.savez(buf, method=np.array(self.method), k=np.array(self.k), samples=self.samples,
                 loc=self.loc, spread=self.spread, fallback_loc=self.fallback_loc,
                 fallback_spread=self.fallback_spread)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> HubScale:
        with np.load(path, allow_pickle=False) as z:
            return cls(str(z["method"]), int(z["k"]), z["samples"], z["loc"], z["spread"],
                       z["fallback_loc"], z["fallback_spread"])
