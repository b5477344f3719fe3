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

import numpy as np

from simdex.layout import HORIZON, WINDOW, delta_slice, tips_slice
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
    """

    flat: np.ndarray
    valid: np.ndarray

    def component(self, name: str) -> np.ndarray:
        """One component ``(k, 2, size)``."""
        c = COMPONENTS.index(name)
        return self.flat[..., BOUNDS[c]:BOUNDS[c] + SIZES[c]]


def motion_features(store: Store, samples: np.ndarray, normalize_fingers: bool = True,
                    block: int = 8192, threads: int = 1) -> MotionFeatures:
    """Features of pool or robot samples ``(k,)`` — the same code for both sides."""
    samples = np.asarray(samples, dtype=np.int64)
    flat = np.empty((len(samples), 2, FEATURE_DIM), np.float32)

    def fill(i: int) -> None:
        flat[i:i + block] = _flat(store, samples[i:i + block], normalize_fingers)

    starts = range(0, len(samples), block)
    if threads <= 1 or len(samples) <= block:
        for i in starts:
            fill(i)
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(fill, starts))
    return MotionFeatures(flat, np.asarray(store.sample_valid[samples]))


def _norm3(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over a last axis of size 3 (much cheaper than ``np.linalg.norm``)."""
    return np.sqrt(x[..., 0] ** 2 + x[..., 1] ** 2 + x[..., 2] ** 2)


def _flat(store: Store, samples: np.ndarray, normalize_fingers: bool) -> np.ndarray:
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
        fg = w[:, :HORIZON, tips_slice(h)]
        if normalize_fingers:
            scale = np.sqrt((fg[:, 0] ** 2).sum(axis=1))
            fg = fg / np.maximum(scale, 1e-6)[:, None, None]
        out[:, h, BOUNDS[2]:BOUNDS[3]] = fg.reshape(k, -1)
        out[:, h, BOUNDS[3]:] = (rel[:, :, h] @ R0[:, h]).reshape(k, -1)  # R_tᵀ (o − o_t)
    return out


def component_distances(anchor: MotionFeatures, i: int, cand: MotionFeatures,
                        rows: np.ndarray | None = None) -> np.ndarray:
    """Distances ``(4, k)`` (tr, rot, fg, ee) from anchor ``i`` to candidates.

    ``rows`` selects the candidates among ``cand``'s samples (default: all of them).
    """
    valid = cand.valid if rows is None else cand.valid[rows]
    dist = np.zeros((4, len(valid)), dtype=np.float64)
    for h, bit in enumerate((LEFT, RIGHT)):
        if not anchor.valid[i] & bit:
            continue  # a hand invalid in the anchor does not vote
        if rows is None:
            diff = cand.flat[:, h] - anchor.flat[i, h]
        else:  # the gathered copy of this hand's rows is worked on in place
            diff = cand.flat[rows, h]
            np.subtract(diff, anchor.flat[i, h], out=diff)
        np.multiply(diff, diff, out=diff)
        sq = np.add.reduceat(diff, BOUNDS, axis=1)  # (k, 4)
        miss = (valid & bit) == 0
        dist += np.where(miss[None], np.inf, np.sqrt(sq.T))
    return dist


def rank_candidates(anchor: MotionFeatures, cand_ids: np.ndarray, uniq: np.ndarray,
                    feats: MotionFeatures, threads: int = 1
                    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Stage II for a batch of anchors.

    Parameters
    ----------
    anchor : features of the ``a`` anchors
    cand_ids : int (a, K) Stage I candidates per anchor, best first (−1 pads)
    uniq : int (u,) sorted distinct candidate ids; ``feats`` are their features
    threads : anchors scored in parallel (numpy releases the GIL in the array work)

    Returns
    -------
    per anchor ``(pos, ranks, rank_sum)``: positions in its Stage I list of the real candidates,
    component ranks (4, k) and their sums (k,).
    """
    def one(i: int):
        pos = np.flatnonzero(cand_ids[i] >= 0)
        rows = np.searchsorted(uniq, cand_ids[i][pos])
        ranks, rsum = fused_ranks(component_distances(anchor, i, feats, rows))
        return pos, ranks, rsum

    if threads <= 1:
        return [one(i) for i in range(len(cand_ids))]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads) as ex:
        return list(ex.map(one, range(len(cand_ids))))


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
