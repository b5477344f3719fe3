"""Stage II of the cascade, ranking (SiMDex §3.2): fine-grained motion similarity.

For a sample starting at frame ``t`` and each hand ``H``, over the 30-step future:

- translation-speed waveform ``v_tr ∈ R^30``: ``v_tr[k] = ‖R_{t+k}ᵀ(o_{t+k+1} − o_{t+k})‖``
  (m per frame), the norm of the delta's translation, ``k = 0 … 29``;
- rotation-speed waveform ``v_rot ∈ R^30``: the norm of the delta's rotation vector (rad/frame);
- finger trajectory ``F_fg ∈ R^{30×15}``: the wrist-local fingertips ``p_H`` of frames
  ``t … t+29``;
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


@dataclass
class MotionFeatures:
    """Stage II features of ``k`` samples, per hand (axis 1: left, right).

    Attributes
    ----------
    tr, rot : float32 (k, 2, 30)
    fg : float32 (k, 2, 30, 15)
    ee : float32 (k, 2, 31, 3)
    valid : uint8 (k,) validity bits of the whole window
    """

    tr: np.ndarray
    rot: np.ndarray
    fg: np.ndarray
    ee: np.ndarray
    valid: np.ndarray


def motion_features(store: Store, samples: np.ndarray) -> MotionFeatures:
    """Features of pool or robot samples ``(k,)`` — the same code for both sides."""
    samples = np.asarray(samples, dtype=np.int64)
    w = store.windows(samples)  # (k, 31, 42)
    start = store.sample_start[samples]
    k = len(samples)
    tr = np.empty((k, 2, HORIZON), np.float32)
    rot = np.empty((k, 2, HORIZON), np.float32)
    fg = np.empty((k, 2, HORIZON, 15), np.float32)
    for h in range(2):
        d = w[:, :HORIZON, delta_slice(h)]
        tr[:, h] = np.linalg.norm(d[..., :3], axis=-1)
        rot[:, h] = np.linalg.norm(d[..., 3:], axis=-1)
        fg[:, h] = w[:, :HORIZON, tips_slice(h)]
    rows = start[:, None] + np.arange(WINDOW)
    pos = np.asarray(store.wrist[rows][..., :3], dtype=np.float32)  # (k, 31, 2, 3)
    R0 = store.wrist_pose(start)[..., :3]                             # (k, 2, 3, 3)
    rel = pos - pos[:, :1]
    ee = np.einsum("khji,kthj->khti", R0, rel).astype(np.float32)     # R_tᵀ (o − o_t)
    return MotionFeatures(tr, rot, fg, ee, np.asarray(store.sample_valid[samples]))


def component_distances(anchor: MotionFeatures, i: int, cand: MotionFeatures
                        ) -> np.ndarray:
    """Distances ``(4, k)`` (tr, rot, fg, ee) from anchor ``i`` to every candidate."""
    dist = np.zeros((4, len(cand.valid)), dtype=np.float64)
    for h, bit in enumerate((LEFT, RIGHT)):
        if not anchor.valid[i] & bit:
            continue  # a hand invalid in the anchor does not vote
        miss = (cand.valid & bit) == 0
        for c, name in enumerate(COMPONENTS):
            a = getattr(anchor, name)[i, h]
            b = getattr(cand, name)[:, h]
            d = np.sqrt(((b - a) ** 2).reshape(len(b), -1).sum(axis=1))
            dist[c] += np.where(miss, np.inf, d)
    return dist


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
        order = np.lexsort((np.arange(k), dist[c]))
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
