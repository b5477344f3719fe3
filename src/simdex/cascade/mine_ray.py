"""Mining on a Ray cluster: the pool split into shards, each held by a Ray actor.

    >>> mine_distributed("out/robot", "out/pool", "out/run", cfg, address="head:6379",
    ...                  shards=64)                                  # doctest: +SKIP

The pool's sample ids are cut into ``shards`` contiguous ranges. Each range is held by one
:class:`PoseShard` actor, which opens the pool from storage every node sees, indexes the range's
pose descriptors in its own pose indexes and answers two calls per batch of anchors:

- **Stage I, pose.** :meth:`PoseShard.search` returns the range's top ``pose_k`` by exact score
  (``simdex.cascade.recall.pose_search``); the driver merges the shard lists into the global top
  ``pose_k`` by (score desc, sample id): the list one index over the whole pool gives.
  Above ``exact_max`` samples the shards share the IVF centroids trained as the one-machine
  indexes are, so every shard probes the same lists and the merge stays exact.
- **Stage II, next to the data.** :meth:`PoseShard.distances` computes the four component
  distances from each anchor to the fused candidates the shard holds; the driver puts them back
  in Stage I order and takes the ranks after the merge.

Language recall, RRF fusion, ranks, deduplication and the run tables are the one-machine code
(:mod:`simdex.cascade.recall`, :mod:`simdex.cascade.ranking`, :mod:`simdex.cascade.mine`) on
the driver. Stage III's flow descriptors are Ray tasks, one per video not yet in the run's
flow cache (:func:`simdex.cascade.rerank.video_descriptors`); the cache is on storage every
node sees, so the descriptors are the one-machine run's bytes.
Anchors go in batches of ``batch``; each finished batch is written to ``_work/`` (a killed run
resumes). Actors are restartable and their calls are retried, so a batch whose worker died is
computed again on the restarted actor, not lost.
"""

from __future__ import annotations

import logging
import os
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from simdex.cascade.mine import proc_status_bytes
from simdex.cascade.recall import (
    Recall,
    RecallConfig,
    build_pose_indexes,
    index_kind,
    pose_descriptors,
    pose_search,
    train_pose_indexes,
)
from simdex.errors import SimdexError
from simdex.store import LEFT, RIGHT, Store

log = logging.getLogger(__name__)

ACTOR_RETRIES = 3
"""Restarts of a dead shard actor, and retries of a call it was running."""


def merge_topk(parts: list[tuple[np.ndarray, np.ndarray]], k: int) -> np.ndarray:
    """Global top ``k`` sample ids ``(a, ≤k)`` (−1 pads) from per-shard (ids, score) lists."""
    ids = np.concatenate([p[0] for p in parts], axis=1)
    sc = np.concatenate([p[1] for p in parts], axis=1)
    k = min(k, ids.shape[1])
    out = np.full((len(ids), k), -1, np.int64)
    for r in range(len(ids)):
        ok = ids[r] >= 0
        i, s = ids[r][ok], sc[r][ok]
        if len(s) > k:  # keep what scores at least the k-th best (its ties included): O(n)
            keep = s >= -np.partition(-s, k - 1)[k - 1]
            i, s = i[keep], s[keep]
        top = np.lexsort((i, -s))[:k]
        out[r, :len(top)] = i[top]
    return out


@dataclass(frozen=True)
class ShardSpec:
    """One shard: pool samples ``lo … hi-1`` of the pool at ``pool``.

    ``centroids`` are the pose indexes' IVF centroids shared by every shard
    (:func:`simdex.cascade.recall.train_pose_indexes`); ``pose`` False builds no index (language
    only).
    """

    pool: str
    lo: int
    hi: int
    pose: bool = True
    centroids: dict | None = None
    nprobe: int = 32
    normalize_fingers: bool = True
    threads: int = 1
    fingers: tuple | None = None  # (2, 5) bools: the robot's fingertips (None: all five)
    idle_thresholds: tuple | None = None  # leave idle samples out (None: index them all)
    codes: str = "float16"  # how the pose indexes store descriptors (RecallConfig.codes)


class PoseShard:
    """A shard's pose indexes and its Stage II features (run as a Ray actor)."""

    def __init__(self, spec: ShardSpec, block: int = 1 << 20):
        from threadpoolctl import threadpool_limits

        from simdex.pool import Pool

        t0 = time.perf_counter()
        # the shard's share of the node's cores for its matrix products
        self._limit = threadpool_limits(max(1, spec.threads))
        self.spec = spec
        self._fingers = None if spec.fingers is None else np.asarray(spec.fingers, bool)
        self.pool = Pool.open(spec.pool)
        from simdex.cascade import pages

        pages.advise_random(self.pool)  # Stage II gathers its candidates' rows at random
        sv = np.asarray(self.pool.sample_valid[spec.lo:spec.hi])
        ok = (sv & (LEFT | RIGHT)) > 0
        if spec.idle_thresholds is not None:
            from simdex.cascade.idle import is_idle

            ok &= ~is_idle(self.pool.motion[spec.lo:spec.hi], spec.idle_thresholds)
        self.indexed = (spec.lo + np.flatnonzero(ok)).astype(np.int64)
        self.indexes = None
        if spec.pose:
            self.indexes = build_pose_indexes(self.pool, self.indexed, spec.centroids, block,
                                              self._fingers, spec.codes)
        self.build_s = time.perf_counter() - t0

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """This shard's exact top ``k`` per query (:func:`simdex.cascade.recall.pose_search`)."""
        return pose_search(self.indexes, queries, k, self.spec.nprobe)

    def distances(self, a_flats: list[np.ndarray], a_valid: np.ndarray, anchor_of: np.ndarray,
                  samples: np.ndarray) -> np.ndarray:
        """Stage II distances ``(s, 4, m)`` float64 of candidate ``samples (m,)`` of this shard
        to anchors ``anchor_of (m,)``, per time scale (rows of each ``a_flats[s]``,
        ``(a, 2, 603)`` float32)."""
        from simdex.cascade.ranking import (
            MotionFeatures,
            component_distances,
            distinct_candidates,
            motion_features,
        )

        uniq, rows = distinct_candidates(samples)  # features once per distinct sample
        feat = motion_features(self.pool, uniq, self.spec.normalize_fingers,
                               fingers=self._fingers)
        # each anchor's candidates, in their order: one sort, not a scan of all per anchor
        order = np.argsort(anchor_of, kind="stable")
        who, starts = np.unique(anchor_of[order], return_index=True)
        groups = list(zip(who.tolist(), np.split(order, starts[1:]), strict=True))
        out = np.zeros((len(a_flats), 4, len(samples)))
        for s, a_flat in enumerate(a_flats):
            anchors = MotionFeatures(np.asarray(a_flat), np.asarray(a_valid))
            for i, sel in groups:
                out[s][:, sel] = component_distances(anchors, i, feat, rows[sel])
        return out

    def stats(self) -> dict:
        """Samples indexed, build seconds, the process id and its resident memory."""
        return {"lo": self.spec.lo, "hi": self.spec.hi, "indexed": int(len(self.indexed)),
                "build_s": round(self.build_s, 3), "pid": os.getpid(),
                "rss_bytes": proc_status_bytes("VmRSS")}


def shard_bounds(n_samples: int, shards: int) -> list[tuple[int, int]]:
    """``shards`` contiguous sample ranges of near-equal size covering ``0 … n_samples-1``."""
    if shards < 1:
        raise SimdexError(f"shards must be positive, not {shards}")
    edges = [n_samples * k // shards for k in range(shards + 1)]
    return list(zip(edges[:-1], edges[1:], strict=True))


def train_shared(pool: Store, indexed: np.ndarray, cfg: RecallConfig,
                 fingers: np.ndarray | None = None) -> tuple[dict[str, np.ndarray | None], str]:
    """The pose indexes' centroids, trained as :meth:`Recall.build` trains them, and the
    index description ``run.json`` records."""
    cent = train_pose_indexes(pool, indexed, cfg, fingers)
    return cent, index_kind(cent, cfg.nprobe)


class ShardSet:
    """The shard actors of one run and the calls the driver makes to them."""

    def __init__(self, pool: Store, shards: int, cfg, centroids: dict | None,
                 cpus_per_shard: float = 1.0, fingers: np.ndarray | None = None):
        from simdex.engines.ray import ray_module

        ray = ray_module()
        self.ray = ray
        self.bounds = shard_bounds(pool.n_samples, shards)
        self.token = secrets.token_hex(4)
        cls = ray.remote(PoseShard)
        threads = max(1, int(cpus_per_shard))
        self.actors = [cls.options(
            name=f"simdex-shard-{self.token}-{k:04d}", num_cpus=cpus_per_shard,
            max_restarts=ACTOR_RETRIES, max_task_retries=ACTOR_RETRIES).remote(ShardSpec(
            str(pool.path.resolve()), lo, hi, cfg.recall.use_pose, centroids, cfg.recall.nprobe,
            cfg.normalize_fingers, threads,
            None if fingers is None else tuple(map(tuple, np.asarray(fingers).tolist())),
            None if cfg.keep_idle else tuple(cfg.idle_thresholds), cfg.recall.codes))
            for k, (lo, hi) in enumerate(self.bounds)]
        self.stats = self.ray.get([a.stats.remote() for a in self.actors])  # waits for builds

    def search(self, queries: np.ndarray, k: int) -> np.ndarray:
        """Merged global top-``k`` pose lists ``(a, ≤k)`` of all shards."""
        q = self.ray.put(np.ascontiguousarray(queries, np.float32))  # sent once to every node
        parts = self.ray.get([a.search.remote(q, k) for a in self.actors])
        return merge_topk(parts, k)

    def distances(self, a_feats: list, cand: np.ndarray) -> list[list[tuple]]:
        """Per time scale (one :class:`MotionFeatures` of the anchors each) and anchor,
        ``(pos, dist (4, n_i))`` for its candidates ``cand[i] >= 0`` in order (as
        :func:`simdex.cascade.ranking.candidate_distances`)."""
        anchor_of, col = np.nonzero(cand >= 0)  # row-major: Stage I order within each anchor
        samples = cand[anchor_of, col]
        shard = np.searchsorted([hi for _, hi in self.bounds], samples, side="right")
        af = self.ray.put([np.asarray(f.flat) for f in a_feats])
        av = self.ray.put(np.asarray(a_feats[0].valid))
        refs, sels = [], []
        for k, actor in enumerate(self.actors):
            sel = np.flatnonzero(shard == k)
            if len(sel):
                refs.append(actor.distances.remote(af, av, anchor_of[sel], samples[sel]))
                sels.append(sel)
        dist = np.zeros((len(a_feats), 4, len(samples)))
        for sel, d in zip(sels, self.ray.get(refs), strict=True):
            dist[:, :, sel] = d
        ends = np.cumsum(np.bincount(anchor_of, minlength=len(cand)))[:-1]
        out = []
        for s, f in enumerate(a_feats):
            parts = np.split(dist[s], ends, axis=1)
            if f.available is not None:
                parts = [p if f.available[j] else np.full_like(p, np.inf)
                         for j, p in enumerate(parts)]
            out.append([(np.flatnonzero(cand[j] >= 0), p) for j, p in enumerate(parts)])
        return out

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a, no_restart=True)


Progress = Callable[[str, int, int], None]


def _search(robot: Store, lang: Recall, shards: ShardSet, anchors: np.ndarray, cfg) -> tuple:
    """Stage I of anchors: the shards' merged pose lists fused with the language lists."""
    rc = cfg.recall
    if rc.use_pose:
        pose_ids = shards.search(pose_descriptors(robot, anchors, fingers=lang.fingers),
                                 rc.pose_k or rc.recall_k)
    else:
        pose_ids = np.full((len(anchors), 0), -1, np.int64)
    return lang.fuse(pose_ids, robot.sample_instruction(anchors), robot.embeddings)


def _batch(robot: Store, pool: Store, lang: Recall, shards: ShardSet, anchors: np.ndarray,
           cfg, meter, hub=None):
    """One batch's wide rows (the table of ``simdex.cascade.mine._run_batch``)."""
    from simdex.cascade.mine import _recall_only_table, ranked_table

    with meter("recall"):
        rec = _search(robot, lang, shards, anchors, cfg)
    if "rank" not in cfg.stages:
        return _recall_only_table(anchors, pool, rec, cfg.keep)

    return ranked_table(robot, pool, anchors, rec, cfg, meter, shards.distances, lang.fingers,
                        hub)


def mine_distributed(robot: str | Path | Store, pool: str | Path | Store, out: str | Path,
                     config=None, address: str | None = None, shards: int = 2,
                     progress: Progress | None = None, cpus_per_shard: float = 1.0,
                     overwrite: bool = False) -> dict:
    """:func:`simdex.cascade.mine.mine` with the pool sharded over Ray actors; returns ``run.json``.

    ``candidates.parquet`` and ``mined.parquet`` equal the one-machine run's byte for byte
    (both rank pose lists by the exact rule of ``simdex.cascade.recall.pose_search``). ``run.json``
    adds ``engine`` (name, shards, per-shard size, build time and resident memory).

    Parameters
    ----------
    robot, pool, out, config : as :func:`simdex.cascade.mine.mine`
    address : the Ray cluster (see :func:`simdex.engines.ray.connect`; None starts one here)
    shards : pool shards, one actor each (about ``n_samples / shards`` samples per actor)
    progress : called as ``progress(stage, done, total)`` after each batch
    cpus_per_shard : CPUs each actor reserves (its BLAS threads)
    """
    from simdex.cascade.mine import MineConfig, prepare_run
    from simdex.outdir import claim

    cfg = config or MineConfig()
    with claim(out, "run", overwrite):
        robot, pool, out, inputs, finished = prepare_run(robot, pool, out, cfg)
        if finished is not None:
            return finished
        return _mine_distributed(robot, pool, out, cfg, inputs, address, shards, progress,
                                 cpus_per_shard)


def _mine_distributed(robot, pool, out: Path, cfg, inputs: dict, address, shards: int,
                      progress, cpus_per_shard) -> dict:
    from simdex.cascade.mine import (
        _Meter,
        anchor_batches,
        finish_run,
        pool_include,
        robot_fingers,
    )
    from simdex.engines.ray import connect
    from simdex.io import atomic_write_parquet

    work = out / "_work"
    meter = _Meter()
    anchors, batches = anchor_batches(robot, cfg)
    owns = connect(address)
    shard_set = None
    try:
        with meter("index"):
            # language lists and the seeded tie order come from the one-machine code
            fingers = robot_fingers(robot)
            lang = Recall(replace(cfg.recall, use_pose=False, use_language=True),
                          fingers=fingers).build(pool, include=pool_include(pool, cfg))
            lang.config = cfg.recall
            centroids, kind = (train_shared(pool, lang.indexed, cfg.recall, fingers)
                               if cfg.recall.use_pose else (None, "none"))
            shard_set = ShardSet(pool, shards, cfg, centroids, cpus_per_shard, fingers)
        hub = None
        if any(not (work / f"batch-{b:06d}.parquet").exists() for b in range(len(batches))):
            # the hub correction from the same Stage I and II code as the batches
            from simdex.cascade.hubs import hub_pass
            from simdex.cascade.mine import stage12

            for name in ("relative_distances", "finger_motion"):
                if getattr(cfg, name):
                    raise SimdexError(f"{name} is not computed on Ray shards yet; mine with "
                                      "the local engine")
            run12 = stage12(robot, cfg, lambda ids: _search(robot, lang, shard_set, ids, cfg),
                            shard_set.distances, fingers)
            with meter("hub"):
                hub = hub_pass(anchors, cfg, run12, pool.sample_episode, len(lang.indexed),
                               work)
        for b, ids in enumerate(batches):
            path = work / f"batch-{b:06d}.parquet"
            if not path.exists():
                atomic_write_parquet(path, _batch(robot, pool, lang, shard_set, ids, cfg, meter,
                                                  hub))
            if progress:
                progress("recall+rank", b + 1, len(batches))
        stats = shard_set.ray.get([a.stats.remote() for a in shard_set.actors])
        build_s = [s["build_s"] for s in shard_set.stats]
        shard_set.close()  # the shards' memory back before Stage III
        shard_set = None
        engine = {"name": "ray", "address": address, "shards": shards, "shard_stats": stats,
                  "shard_build_s": build_s}
        # Stage III: one Ray task per video not yet in the flow cache, which every node sees
        from simdex.engines.ray import RayEngine

        return finish_run(robot, pool, out, cfg, inputs, anchors, len(batches), lang, kind,
                          meter, progress, extra={"engine": engine},
                          engine=RayEngine(address=address))
    finally:
        if shard_set is not None:
            shard_set.close()
        if owns:
            from simdex.engines.ray import ray_module

            ray_module().shutdown()
