"""Earlier retrieval methods, run on the same pool, anchors and features as the cascade.

- **Behavior Retrieval-style exhaustive search** (:func:`exhaustive_search`): every anchor is
  compared with every pool sample by one distance over the Stage II features
  (:func:`simdex.cascade.ranking.motion_features`, each component divided by its RMS over the
  pool so no component dominates), the way Behavior Retrieval compares a task embedding with
  the embedding of every prior sample. No recall stage, no rank fusion.
- **STRAP-style subsequence DTW** (:func:`strap_search`): every anchor window (31 frames) is
  aligned by subsequence dynamic time warping against every whole pool trajectory; each
  trajectory contributes its best-matching segment and trajectories are ranked by alignment
  cost. Per-frame features are the Stage II quantities per hand: translation speed, rotation
  speed and the 15 wrist-local fingertip coordinates divided by their norm, z-scored over the
  pool; a hand valid in the anchor but not in the pool frame costs :data:`MISSING`.

Both return per-anchor lists of pool episodes (one entry per episode, best first), scored like
the cascade's in :mod:`simdex.bench.retrieval`.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from simdex.cascade.ranking import BOUNDS, SIZES, dedup_by_episode, motion_features
from simdex.layout import WINDOW, delta_slice, tips_slice
from simdex.store import LEFT, RIGHT, Store

log = logging.getLogger(__name__)

MISSING = 10.0
"""Per-frame cost (z-score units) of a hand missing in the pool frame."""


def exhaustive_search(robot: Store, anchors: np.ndarray, pool: Store, keep: int = 100,
                      block: int = 65536) -> list[np.ndarray]:
    """Per anchor, pool episodes ``(≤ keep,)`` by exhaustive Stage II feature distance."""
    cand = np.flatnonzero(np.asarray(pool.sample_valid) > 0)
    pf = motion_features(pool, cand)
    af = motion_features(robot, anchors)
    flat = pf.flat                        # (n, 2, 603), scaled in place (4.8 GB at 1M samples)
    scale = np.ones(flat.shape[-1], np.float32)
    for b, s in zip(BOUNDS, SIZES, strict=True):
        seg = flat[..., b:b + s]
        scale[b:b + s] = max(float(np.sqrt(np.mean(seg * seg))), 1e-9)
    flat /= scale
    a_flat = af.flat / scale
    episodes = pool.sample_episode[cand]
    out = []
    for i in range(len(anchors)):
        dist = np.zeros(len(cand))
        for h, bit in enumerate((LEFT, RIGHT)):
            if not af.valid[i] & bit:
                continue
            d = np.empty(len(cand))
            for j in range(0, len(cand), block):
                diff = flat[j:j + block, h] - a_flat[i, h]
                d[j:j + block] = np.sqrt(np.einsum("kd,kd->k", diff, diff))
            dist += np.where((pf.valid & bit) > 0, d, np.inf)
        order = np.argsort(dist, kind="stable")
        order = order[np.isfinite(dist[order])]
        out.append(episodes[dedup_by_episode(order, episodes, keep)])
    return out


def frame_features(store: Store, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame features ``(k, 2, 17)`` float32 and validity bits ``(k,)`` uint8."""
    a = np.asarray(store.action[frames], np.float32)
    out = np.zeros((len(frames), 2, 17), np.float32)
    for h in range(2):
        d = a[:, delta_slice(h)]
        out[:, h, 0] = np.linalg.norm(d[:, :3], axis=1)
        out[:, h, 1] = np.linalg.norm(d[:, 3:], axis=1)
        p = a[:, tips_slice(h)]
        out[:, h, 2:] = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-6)
    return out, np.asarray(store.valid[frames])


def _cost(af: np.ndarray, av: np.ndarray, pf: np.ndarray, pv: np.ndarray) -> np.ndarray:
    """Frame costs ``(A, W, E, T)`` of anchor frames (A, W, 2, F) against pool frames
    (E, T, 2, F); ``av`` (A, W) and ``pv`` (E, T) validity bits."""
    A, W = af.shape[:2]
    E, T = pf.shape[:2]
    cost = np.zeros((A, W, E, T), np.float32)
    for h, bit in enumerate((LEFT, RIGHT)):
        a, p = af[:, :, h], pf[:, :, h]
        sq = ((a * a).sum(-1)[:, :, None, None] + (p * p).sum(-1)[None, None]
              - 2.0 * np.einsum("awf,etf->awet", a, p))
        d = np.sqrt(np.maximum(sq, 0.0))
        d = np.where(((pv & bit) > 0)[None, None], d, MISSING)
        cost += np.where(((av & bit) > 0)[:, :, None, None], d, 0.0)
    return cost


def subsequence_dtw(cost: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best subsequence alignment of each query against each trajectory.

    Parameters
    ----------
    cost : float32 (A, W, E, T) frame costs (query frame by trajectory frame)
    lengths : int (E,) trajectory lengths (frames past them are padding)

    Returns
    -------
    total : float64 (A, E) cost of the best alignment (free start and end in the trajectory)
    start : int64 (A, E) trajectory frame where that alignment starts
    """
    A, W, E, T = cost.shape
    prev = cost[:, 0].astype(np.float64)                            # (A, E, T)
    pstart = np.broadcast_to(np.arange(T), (A, E, T)).copy()
    for i in range(1, W):
        c = cost[:, i].astype(np.float64)
        # diagonal and vertical moves for every column at once; horizontal ones in a scan
        diag = np.concatenate([np.full((A, E, 1), np.inf), prev[..., :-1]], axis=-1)
        dstart = np.concatenate([pstart[..., :1], pstart[..., :-1]], axis=-1)
        take_d = diag < prev
        best = np.where(take_d, diag, prev)
        bstart = np.where(take_d, dstart, pstart)
        cur, cstart = np.empty_like(best), np.empty_like(bstart)
        cur[..., 0], cstart[..., 0] = best[..., 0] + c[..., 0], bstart[..., 0]
        for j in range(1, T):
            left = cur[..., j - 1] < best[..., j]
            cur[..., j] = np.where(left, cur[..., j - 1], best[..., j]) + c[..., j]
            cstart[..., j] = np.where(left, cstart[..., j - 1], bstart[..., j])
        prev, pstart = cur, cstart
    pad = np.arange(T)[None, :] >= lengths[:, None]                 # (E, T)
    prev = np.where(pad[None], np.inf, prev)
    end = np.argmin(prev, axis=-1)                                  # (A, E)
    total = np.take_along_axis(prev, end[..., None], -1)[..., 0]
    start = np.take_along_axis(pstart, end[..., None], -1)[..., 0]
    return total, start


def strap_search(robot: Store, anchors: np.ndarray, pool: Store, keep: int = 100,
                 block: int = 8) -> list[np.ndarray]:
    """Per anchor, pool episodes ``(≤ keep,)`` ranked by subsequence-DTW cost."""
    first, n = pool.column("first_frame"), pool.column("n_frames")
    eps = np.flatnonzero(n >= WINDOW)
    T = int(n[eps].max())
    rows = np.minimum(first[eps, None] + np.arange(T), first[eps, None] + n[eps, None] - 1)
    pf, pv = frame_features(pool, rows.reshape(-1))
    mu = pf.reshape(-1, 17).mean(0)
    sd = pf.reshape(-1, 17).std(0) + 1e-6
    pf = ((pf - mu) / sd).reshape(len(eps), T, 2, 17)
    pv = pv.reshape(len(eps), T)
    arows = robot.sample_start[anchors][:, None] + np.arange(WINDOW)
    af, av = frame_features(robot, arows.reshape(-1))
    af = ((af - mu) / sd).reshape(len(anchors), WINDOW, 2, 17)
    av = av.reshape(len(anchors), WINDOW)
    out = []
    for i in range(0, len(anchors), block):
        total, _ = subsequence_dtw(_cost(af[i:i + block], av[i:i + block], pf, pv), n[eps])
        for t in total:
            order = np.argsort(t, kind="stable")[:keep]
            out.append(eps[order])
    return out


def _small_pool(work: Path, per_skill: int, workers: int) -> Store:
    """The first ``per_skill`` synthetic episodes of each skill of the retrieval pool, linked
    into their own root and built into their own pool."""
    from simdex.pool import Pool

    src = work / "human" / "synth"
    root = work / "peer_human"
    shutil.rmtree(root, ignore_errors=True)
    for skill in sorted(p.name for p in src.iterdir() if p.is_dir()):
        (root / skill).mkdir(parents=True)
        for i in range(per_skill):
            for ext in (".hdf5", ".mp4"):
                f = src / skill / f"{i}{ext}"
                if f.exists():
                    (root / skill / f.name).symlink_to(f.resolve())
    return Pool.build(root, work / "peer_pool", workers=workers)


def compare_peers(work: Path, robot: Store, cfg) -> dict:
    """precision@k and wall time of the cascade and both peers on a small pool."""
    from simdex.bench import data as bd
    from simdex.bench.runs import mine_config, run_config, score_runs, slug
    from simdex.cascade.mine import anchor_samples

    pool = _small_pool(work, cfg.peer_per_skill, cfg.workers)
    anchors = anchor_samples(robot, cfg.peer_anchor_stride)
    pool_task = np.asarray(pool.column("task"))
    truth = bd.robot_truth(robot)
    a_ep = robot.sample_episode[anchors]
    rows = []
    runs = work / "runs_peer"
    for name in ("pose: recall + rank", "recall + rank", "recall + rank + rerank"):
        mcfg = mine_config(name, cfg, stride=cfg.peer_anchor_stride)
        mcfg = replace(mcfg, recall=replace(mcfg.recall,
                                            recall_k=min(cfg.recall_k, pool.n_samples)))
        run_config(robot, pool, runs / slug(name), mcfg, work / "flow_cache_peer")
    for name, res in score_runs(robot, pool, runs, ["pose: recall + rank", "recall + rank",
                                                    "recall + rank + rerank"], cfg).items():
        rows.append({"method": f"simdex {name}", "p": res["p"], "wall_s": res["wall_s"]})
    for method, fn in (("exhaustive all-pairs (Behavior Retrieval-style)", exhaustive_search),
                       ("subsequence DTW (STRAP-style)", strap_search)):
        t = time.perf_counter()
        lists = fn(robot, anchors, pool)
        wall = time.perf_counter() - t
        lst = [(int(a_ep[i]), 0, e, e) for i, e in enumerate(lists)]
        rows.append({"method": method, "p": bd.precision_at(lst, pool_task, truth),
                     "wall_s": wall})
    base = rows[0]["wall_s"]
    for r in rows:
        r["ratio"] = r["wall_s"] / base if base > 0 else float("nan")
    return {"rows": rows, "pool_episodes": pool.n_episodes, "pool_samples": pool.n_samples,
            "anchors": int(len(anchors))}
