"""Hub samples: pool windows that top the lists of a large share of the anchors.

In high-dimensional nearest-neighbour search a few items sit close to everything (Radovanović et
al., 2010). In a mining run they take one of the ``per_anchor`` places of most anchors while
teaching a policy nothing specific: on the real G1 run one EgoDex window at rest topped 3,270 of
3,338 anchors. :func:`hubness` measures it, per run, on the final lists: ``N_k(x)``, the number
of anchors whose top ``k = per_anchor`` holds sample ``x``; the largest share ``max N_k / anchors``
and the skewness of ``N_k`` over the indexed pool (0 for a fair spread, large with hubs).
:func:`cap_hubs` reduces it: no sample may serve more than ``cap`` anchors in the mined subset;
an anchor that loses a place to the cap takes its next candidate instead (the budget refilled).

The cap mends the subset, not the lists. :func:`hub_pass` fits a correction of the lists
themselves (``MineConfig.hub``: CSLS local scaling or mutual proximity,
:class:`simdex.cascade.ranking.HubScale`) on the run's anchors before the batches: a batch-level
step, since a window's closeness to the anchors in general needs every anchor's Stage I and II
lists. Measured on the real G1 runs (``docs/benchmarks.md``, "mined-hubs"), mutual proximity
spreads the hubs but takes the task signal with them (every G1 anchor is one task), and
``MineConfig.relative_distances`` with ``skip_episode_starts`` does more for the lists at a cost
in synthetic precision; all are off by default.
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


HUB_PROBE = 8192
"""Anchors whose Stage I and II lists fit the hub correction (:func:`hub_pass`): every anchor of
a run up to this many, else this many spread evenly over them (the statistics of a pool
sample's nearest anchors need a sample of the anchors, not all of a million)."""


def probe_anchors(anchors: np.ndarray) -> np.ndarray:
    """The anchors :func:`hub_pass` measures: all, or :data:`HUB_PROBE` evenly spaced."""
    if len(anchors) <= HUB_PROBE:
        return anchors
    return anchors[np.linspace(0, len(anchors) - 1, HUB_PROBE).round().astype(np.int64)]


def plain_top(episodes: np.ndarray, cand: np.ndarray, per_scale: list, keep: int
              ) -> np.ndarray:
    """Each anchor's top ``keep`` samples (one per source episode) by Stage II's plain rank
    sum, without a hub correction: the lists a correction is measured against.

    ``episodes`` is the pool's ``sample_episode``; ``cand (a, K)`` and ``per_scale`` as in
    :func:`simdex.cascade.ranking.batch_ranks`.
    """
    from simdex.cascade.ranking import batch_dedup, batch_ranks

    n, _, rsum, _ = batch_ranks(per_scale, cand.shape[1])
    order = np.argsort(rsum, axis=1, kind="stable")
    r, j, _ = batch_dedup(order, np.asarray(episodes)[np.maximum(cand, 0)], n, keep)
    return cand[r, order[r, j]]


def hub_pass(anchors: np.ndarray, cfg, stage12, episodes: np.ndarray, n_indexed: int,
             work, chunk: int = 512):
    """The hub correction of a run (``cfg.hub``), fitted on its probe anchors; None for none.

    ``stage12(ids)`` returns ``(cand (a, K), per_scale)`` of anchors ``ids``: Stage I's lists
    and Stage II's distances (:func:`simdex.cascade.ranking.candidate_distances` per time
    scale), the same code the batches run, locally or on Ray shards. The correction and its
    record (``hub.json``: method, k, probe anchors, the hubness of the uncorrected lists) are
    kept in ``work`` so a resumed run does not measure again. A run with fewer probe anchors
    or indexed pool samples than ``cfg.hub_k`` falls back to no correction with a warning.
    """
    import json
    import logging
    from pathlib import Path

    from simdex.cascade.ranking import HubScale, hub_entries
    from simdex.io import atomic_write_json

    if cfg.hub == "none" or "rank" not in cfg.stages:
        return None
    work = Path(work)
    path, info_path = work / "hub.npz", work / "hub.json"
    if path.exists() and info_path.exists():
        return HubScale.load(path)
    probe = probe_anchors(anchors)
    if min(len(probe), n_indexed) < cfg.hub_k:
        logging.getLogger(__name__).warning(
            "hub correction %s needs at least hub_k=%d anchors and pool samples (here %d and "
            "%d); ranking without it", cfg.hub, cfg.hub_k, len(probe), n_indexed)
        atomic_write_json(info_path, {"method": "none", "requested": cfg.hub, "k": cfg.hub_k,
                                      "fallback": True, "probe_anchors": int(len(probe))})
        return None
    ids, dist, plain = [], [], []
    for i in range(0, len(probe), chunk):
        cand, per_scale = stage12(probe[i:i + chunk])
        s, d = hub_entries(cand, per_scale)
        ids.append(s)
        dist.append(d)
        plain.append(plain_top(episodes, cand, per_scale, cfg.per_anchor))
    scale = HubScale.fit(np.concatenate(ids), np.concatenate(dist), cfg.hub, cfg.hub_k)
    scale.save(path)
    info = {"method": cfg.hub, "k": cfg.hub_k, "fallback": False,
            "probe_anchors": int(len(probe)), "samples_fitted": int(len(scale.samples)),
            "uncorrected": hubness(np.concatenate(plain), n_indexed, len(probe))}
    atomic_write_json(info_path, json.loads(json.dumps(info)))
    return scale
