"""Hub samples: pool windows that top the lists of a large share of the anchors.

In high-dimensional nearest-neighbour search a few items sit close to everything (Radovanović et
al., 2010). In a mining run they take one of the ``per_anchor`` places of most anchors while
teaching a policy nothing specific: on the real G1 run one EgoDex window at rest topped 3,270 of
3,338 anchors. :func:`hubness` measures it, per run, on the final lists: ``N_k(x)``, the number
of anchors whose top ``k = per_anchor`` holds sample ``x``; the largest share ``max N_k / anchors``
and the skewness of ``N_k`` over the indexed pool (0 for a fair spread, large with hubs).
:func:`cap_hubs` reduces it: no sample may serve more than ``cap`` anchors in the mined subset;
an anchor that loses a place to the cap takes its next candidate instead (the budget refilled).
"""

from __future__ import annotations

import math

import numpy as np


def hubness(samples: np.ndarray, n_items: int, n_anchors: int) -> dict:
    """k-occurrence statistics of the (anchor, sample) choices ``samples (m,)`` (one entry per
    choice), over ``n_items`` pool samples that could have been chosen."""
    uniq, counts = np.unique(np.asarray(samples, np.int64), return_counts=True)
    n = max(int(n_items), len(uniq), 1)
    mu = counts.sum() / n
    zeros = n - len(uniq)
    m2 = (((counts - mu) ** 2).sum() + zeros * mu ** 2) / n
    m3 = (((counts - mu) ** 3).sum() + zeros * (-mu) ** 3) / n
    top = int(counts.argmax()) if len(counts) else -1
    return {"max_share": float(counts.max() / n_anchors) if len(counts) and n_anchors else 0.0,
            "top_sample": int(uniq[top]) if top >= 0 else -1,
            "top_anchors": int(counts[top]) if top >= 0 else 0,
            "skewness": float(m3 / m2 ** 1.5) if m2 > 0 else 0.0,
            "distinct": int(len(uniq))}


MIN_CAP = 10
"""The cap never goes below this many anchors: in a small run, ten neighbouring anchors sharing
a window is what similar motion looks like, not a hub."""


def hub_cap(share: float | None, n_anchors: int) -> int | None:
    """Anchors one sample may serve: ``ceil(share · n_anchors)``, at least :data:`MIN_CAP`;
    None for no cap."""
    return None if share is None else max(MIN_CAP, math.ceil(share * n_anchors))


def cap_hubs(anchor: np.ndarray, sample: np.ndarray, rank: np.ndarray, per_anchor: int,
             cap: int | None) -> np.ndarray:
    """Which (anchor, candidate) rows make the mined subset.

    Each anchor takes its candidates in rank order until it has ``per_anchor``, skipping a
    sample that already serves ``cap`` anchors. Rank level by rank level; within a level, the
    anchors with the lowest id are served first. Deterministic.

    Parameters
    ----------
    anchor, sample, rank : (m,) one row per kept candidate (rank 1-based within its anchor)

    Returns
    -------
    bool (m,): the row is mined
    """
    anchor, sample, rank = (np.asarray(x, np.int64) for x in (anchor, sample, rank))
    chosen = np.zeros(len(anchor), bool)
    if cap is None:
        chosen[rank <= per_anchor] = True
        return chosen
    _, a_idx = np.unique(anchor, return_inverse=True)
    _, s_idx = np.unique(sample, return_inverse=True)
    taken = np.zeros(a_idx.max() + 1 if len(a_idx) else 0, np.int64)
    count = np.zeros(s_idx.max() + 1 if len(s_idx) else 0, np.int64)
    for level in np.unique(rank):
        rows = np.flatnonzero(rank == level)
        rows = rows[taken[a_idx[rows]] < per_anchor]
        if not len(rows):
            continue
        o = np.lexsort((anchor[rows], s_idx[rows]))  # grouped by sample, anchors in id order
        rows = rows[o]
        ss = s_idx[rows]
        within = np.arange(len(rows)) - np.searchsorted(ss, ss, side="left")
        grant = rows[within < cap - count[ss]]
        chosen[grant] = True
        np.add.at(count, s_idx[grant], 1)
        np.add.at(taken, a_idx[grant], 1)
    return chosen
