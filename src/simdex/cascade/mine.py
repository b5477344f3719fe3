"""The mining cascade end to end (SiMDex §3.2): anchors → recall → ranking → re-ranking → run.

    >>> from simdex import mine, MineConfig                      # doctest: +SKIP
    >>> mine("out/robot", "out/pool", "out/run", MineConfig(per_anchor=10))

A run directory holds ``run.json`` (config, input checksums, counts, time and peak memory per
stage), ``candidates.parquet`` (per anchor and kept candidate, one row per stage that ran, with
that stage's ``rank`` and ``score``) and ``mined.parquet`` (the mined subset). Anchors are
processed in batches; each finished batch is written to ``_work/`` so a killed run resumes, and
``candidates.parquet``/``mined.parquet`` are byte-identical for the same inputs and config.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from simdex.cascade import pages
from simdex.cascade.idle import IDLE_THRESHOLDS, is_idle
from simdex.cascade.ranking import (
    batch_dedup,
    batch_ranks,
    candidate_distances,
    distinct_candidates,
    motion_features,
)
from simdex.cascade.recall import Recall, RecallConfig, pose_descriptors
from simdex.engines.local import default_workers
from simdex.errors import SimdexError, check_int, check_number
from simdex.io import atomic_write_json, atomic_write_parquet, read_json, sha256_file, thread_map
from simdex.store import Store, store_checksum, write_sealed  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

STAGES = ("recall", "rank", "rerank")
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class MineConfig:
    """Cascade settings (recorded in ``run.json``).

    Attributes
    ----------
    stages : which stages run, in order, a prefix of ("recall", "rank", "rerank")
    anchor_stride : one anchor every this many frames of each robot episode
    per_anchor : mined samples kept per anchor (after deduplication by source episode)
    rerank_k : Stage II list length each anchor hands to Stage III (≥ per_anchor)
    budget : cap on the mined subset's size in samples (the best-ranked kept:
        :func:`simdex.cascade.run.subset_order`), None for no cap
    batch : anchors per unit of work (the resume granularity; Stage I searches them at once)
    threads : processes (threads in a small run, see :data:`PROCESS_MIN_ANCHORS`) mining
        Stages I and II, and processes computing Stage III's flow descriptors (0: all
        cores); results do not depend on it
    recall : Stage I settings
    normalize_fingers : Stage II finger trajectories divided by the initial fingertip norm
    flow : Stage III settings (``simdex.cascade.flow.FlowConfig`` fields), None for defaults
    time_scales : playback rates at which each anchor's window is compared in Stage II (its
        motion over ``30·r`` frames resampled to 30 steps); each candidate keeps its best rate
        (:func:`simdex.cascade.ranking.best_time_scale`). ``(1.0,)`` compares as recorded;
        ``"auto"`` (the default) the rates the robot store's fitted speed ratio suggests
        (:func:`simdex.robot.align.suggested_time_scales`), ``(1.0,)`` when it has none
    align : read the robot store through its alignment (``simdex robot align``) when it has one
    allow_stale_align : apply an alignment fitted to another pool, or to this pool before it
        changed (its checksum differs), with a warning; by default that refuses to mine
    keep_idle : mine idle anchors and index idle pool windows too (:mod:`simdex.cascade.idle`);
        by default neither is
    idle_thresholds : wrist m/s, rotation rad/s, fingertip m/s below which a window is idle
    rerank_weight : Stage III's weight in its fusion with Stage II's rank (Stage II's is 1; a
        large one, e.g. 1e6, lets flow alone reorder, the first wave's rule). 0.05 by
        measurement: on the benchmarks' clips flow is a weak signal, so it breaks Stage II's
        near-ties and moves nothing else (``docs/benchmarks.md``, "stage3"); see
        :func:`simdex.cascade.flow.rerank_order`
    max_anchor_share : no sample serves more than this share of the anchors in the mined subset
        (:mod:`simdex.cascade.hubs`; the next candidates refill the places); None: no cap
    hub : the hub correction of Stage II's component distances before they are ranked
        (:class:`simdex.cascade.ranking.HubScale`): "csls" (local scaling), "mp" (mutual
        proximity) or "none"; fitted on the run's anchors before the batches
        (:func:`simdex.cascade.hubs.hub_pass`). The cap (``max_anchor_share``) stays the
        backstop on the mined subset
    hub_k : the nearest anchors whose distances make a pool sample's local scale
    relative_distances : Stage II compares each hand's component as ``‖a − x‖ / (‖a‖ + ‖x‖)``
        (:func:`simdex.cascade.ranking.component_distances`), not as ``‖a − x‖``; local
        engine only
    skip_episode_starts : leave out of Stage I the pool windows that start before their
        episode's hands settle (:func:`simdex.cascade.idle.episode_start`)
    finger_motion : Stage II's finger trajectory less its first frame (how the fingers move,
        not the grip they hold, which Stage I matched),
        :func:`simdex.cascade.ranking.motion_features`; local engine only
    max_pool_share : the mined subset holds at most this share of the pool's samples, the
        best-ranked kept (the paper mines 1.49M of 32M samples, "under 5 %": selective, not a
        re-draw of the pool); with ``budget`` the smaller cap holds. It binds where anchors'
        lists unite to much of a small pool (the bundled EgoDex sample: 289 of 1,330 at
        per_anchor 10); None: no cap
    """

    stages: tuple[str, ...] = ("recall", "rank", "rerank")
    anchor_stride: int = 10
    per_anchor: int = 10
    rerank_k: int = 30
    budget: int | None = None
    batch: int = 2048
    threads: int = 0
    recall: RecallConfig = field(default_factory=RecallConfig)
    normalize_fingers: bool = True
    flow: dict | None = None
    time_scales: tuple[float, ...] | str = "auto"
    align: bool = True
    allow_stale_align: bool = False
    keep_idle: bool = False
    idle_thresholds: tuple[float, float, float] = IDLE_THRESHOLDS
    max_anchor_share: float | None = 0.05
    max_pool_share: float | None = 0.05
    rerank_weight: float = 0.05
    hub: str = "none"
    hub_k: int = 10
    relative_distances: bool = False
    skip_episode_starts: bool = False
    finger_motion: bool = False

    def __post_init__(self):
        if not self.stages or tuple(self.stages) != STAGES[:len(self.stages)]:
            raise SimdexError(f"stages must be a prefix of {STAGES}, not {self.stages}")
        for name in ("per_anchor", "anchor_stride", "batch", "rerank_k"):
            check_int(name, getattr(self, name))
        check_int("budget", self.budget, none_ok=True)
        check_int("threads", self.threads, minimum=0)
        if self.time_scales != "auto":
            ts = tuple(self.time_scales) if not isinstance(self.time_scales, str) else ()
            if not ts or len(set(ts)) != len(ts) or not all(
                    isinstance(r, (int, float)) and not isinstance(r, bool) and 0.25 <= r <= 4
                    for r in ts):
                raise SimdexError(f"time_scales must be 'auto' or distinct rates in [0.25, 4], "
                                  f"not {self.time_scales!r}")
            object.__setattr__(self, "time_scales", tuple(float(r) for r in ts))
        th = tuple(self.idle_thresholds)
        if len(th) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                   and 0 <= v < float("inf") for v in th):
            raise SimdexError(f"idle_thresholds must be 3 numbers >= 0, not {th}")
        object.__setattr__(self, "idle_thresholds", tuple(float(v) for v in th))
        check_number("rerank_weight", self.rerank_weight, minimum=0)
        from simdex.cascade.ranking import HUB_METHODS

        if self.hub not in HUB_METHODS:
            raise SimdexError(f"hub must be one of {', '.join(HUB_METHODS)}, not {self.hub!r}")
        check_int("hub_k", self.hub_k)
        if self.flow:  # a bad Stage III setting fails here, not after Stages I and II
            from simdex.cascade.flow import FlowConfig

            try:
                FlowConfig(**self.flow)
            except TypeError as e:
                raise SimdexError(f"flow: {e}") from None
        for name in ("max_anchor_share", "max_pool_share"):
            v = getattr(self, name)
            if v is not None:
                check_number(name, v, minimum=1e-9)
                if v > 1:
                    raise SimdexError(f"{name} must be in (0, 1], not {v}")

    def subset_cap(self, pool_samples: int) -> int | None:
        """The most samples the mined subset may hold in a pool of ``pool_samples`` (``budget``
        and ``max_pool_share`` together; at least 1), None for no cap."""
        caps = [c for c in (self.budget, None if self.max_pool_share is None else
                            max(1, int(self.max_pool_share * pool_samples))) if c is not None]
        return min(caps) if caps else None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["stages"] = list(self.stages)
        d["time_scales"] = (self.time_scales if self.time_scales == "auto"
                            else list(self.time_scales))
        d["idle_thresholds"] = list(self.idle_thresholds)
        return d

    @property
    def keep(self) -> int:
        """Candidates each anchor keeps out of Stage II (twice ``per_anchor`` without Stage III
        when hubs are capped, so capped places can be refilled)."""
        if "rerank" in self.stages:
            return max(self.rerank_k, self.per_anchor)
        return self.per_anchor * (1 if self.max_anchor_share is None else 2)


def anchor_samples(robot: Store, stride: int) -> np.ndarray:
    """Robot sample ids taken every ``stride`` frames of every episode (with a valid hand)."""
    first = robot.column("first_sample")
    n = robot.column("n_samples")
    ids = np.concatenate([f + np.arange(0, k, stride) for f, k in zip(first, n, strict=True)]
                         ) if len(n) else np.zeros(0, np.int64)
    ids = ids.astype(np.int64)
    return ids[np.asarray(robot.sample_valid)[ids] > 0]


def robot_fingers(robot: Store) -> np.ndarray | None:
    """The fingertips the robot's hands have, (2, 5) bool, or None when they have all five
    (then every descriptor is the paper's, unchanged)."""
    from simdex.robot.align import finger_set

    f = finger_set(robot)
    return None if f.all() else f


def anchor_batches(robot: Store, cfg: MineConfig) -> tuple[np.ndarray, list[np.ndarray]]:
    """The run's anchors (idle ones left out unless ``keep_idle``) and their batches (the units
    of work)."""
    anchors = anchor_samples(robot, cfg.anchor_stride)
    if len(anchors) == 0:
        raise SimdexError(f"{robot.path}: no anchors (no valid robot samples)")
    if not cfg.keep_idle:
        moving = anchors[~is_idle(robot.motion[anchors], cfg.idle_thresholds)]
        if len(moving) == 0:
            raise SimdexError(f"{robot.path}: every anchor is idle (below "
                              f"{cfg.idle_thresholds}); nothing to mine (--keep-idle mines "
                              "them anyway)")
        anchors = moving
    return anchors, [anchors[i:i + cfg.batch] for i in range(0, len(anchors), cfg.batch)]


def pool_include(pool: Store, cfg: MineConfig) -> np.ndarray | None:
    """Which pool samples Stage I may return, bool ``(n_samples,)``: the moving ones, or None
    (all) with ``keep_idle``; without the episode-start windows with ``skip_episode_starts``."""
    include = None if cfg.keep_idle else ~is_idle(pool.motion, cfg.idle_thresholds)
    if cfg.skip_episode_starts:
        from simdex.cascade.idle import episode_start

        start = episode_start(pool)
        include = ~start if include is None else include & ~start
    return include


def idle_counts(robot: Store, pool: Store, cfg: MineConfig) -> dict:
    """For ``run.json``: idle anchors left out and idle pool windows not indexed."""
    all_anchors = anchor_samples(robot, cfg.anchor_stride)
    idle_a = int(is_idle(robot.motion[all_anchors], cfg.idle_thresholds).sum())
    idle_p = int(is_idle(pool.motion, cfg.idle_thresholds).sum())
    return {"idle_anchors": idle_a, "anchors_total": int(len(all_anchors)),
            "idle_pool_samples": idle_p, "skipped": not cfg.keep_idle}


class _Meter:
    """Wall time, peak resident memory (Linux: VmHWM, reset per measurement) and page faults
    (``[minor, major]``, of the process measuring) per stage."""

    def __init__(self):
        self.time: dict[str, float] = {}
        self.peak: dict[str, int] = {}
        self.faults: dict[str, list[int]] = {}

    def __call__(self, stage: str):
        meter = self

        class _Ctx:
            def __enter__(self):
                _reset_peak()
                self.f = _faults()
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                meter.time[stage] = meter.time.get(stage, 0.0) + time.perf_counter() - self.t
                meter.peak[stage] = max(meter.peak.get(stage, 0), _peak_bytes())
                meter.add_faults(stage, [b - a for a, b in zip(self.f, _faults(), strict=True)])

        return _Ctx()

    def add_faults(self, stage: str, faults: list[int]) -> None:
        old = self.faults.get(stage, [0, 0])
        self.faults[stage] = [old[0] + faults[0], old[1] + faults[1]]


def _faults() -> list[int]:
    """This process's page faults so far, ``[minor, major]`` (a major one read a page from
    disk: an evicted page of a memory-mapped file read again)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return [ru.ru_minflt, ru.ru_majflt]


def _reset_peak() -> None:
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def proc_status_bytes(field: str) -> int:
    """A memory figure of this process from ``/proc/self/status`` (``VmHWM``, ``VmRSS``), in
    bytes; 0 where there is no ``/proc``."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _peak_bytes() -> int:
    import resource

    return (proc_status_bytes("VmHWM")
            or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)


def _batch_table(pool: Store, anchors: np.ndarray, rec: tuple, per_scale: list,
                 scales: np.ndarray, keep: int, hub=None) -> pa.Table:
    """Rows for one batch: per anchor, its kept candidates with recall and rank results.

    ``per_scale`` is ``distances``' result (per time scale, per anchor ``(pos, dist)``);
    each candidate keeps its best time scale; ranks after deduplication are positions in the
    deduplicated list. ``hub`` (a :class:`simdex.cascade.ranking.HubScale`) corrects the
    distances before they are ranked.
    """
    cand, rscore, prank, lrank = rec
    if hub is not None:
        per_scale = [[(pos, hub.correct(cand[i][pos], d)) for i, (pos, d) in enumerate(ps)]
                     for ps in per_scale]
    n, ranks, rsum, which = batch_ranks(per_scale, cand.shape[1])
    order = np.argsort(rsum, axis=1, kind="stable")  # stage2_order: ties by Stage I order
    r, j, place = batch_dedup(order, pool.sample_episode[np.maximum(cand, 0)], n, keep)
    c = order[r, j]
    cols = {"anchor": anchors[r], "sample": cand[r, c], "recall_rank": c + 1,
            "recall_score": rscore[r, c], "pose_rank": prank[r, c], "lang_rank": lrank[r, c],
            "rank_rank": place, "rank_score": rsum[r, c]}
    for k, name in enumerate(("r_tr", "r_rot", "r_fg", "r_ee")):
        cols[name] = ranks[r, k, c]
    cols["time_scale"] = np.asarray(scales, np.float64)[which[r, c]]
    return _table(cols)


def _batch_tables(pool: Store, anchors: np.ndarray, rec: tuple, per_scale: list,
                  scales: np.ndarray, keep: int, threads: int, hub=None) -> list[pa.Table]:
    """:func:`_batch_table` of runs of consecutive anchors on ``threads`` threads (its sorts
    release the GIL), in anchor order: the same rows as one call."""
    if len(anchors) < 2 * threads:
        threads = 1
    cuts = np.linspace(0, len(anchors), threads + 1).astype(int)

    def run(j: int) -> pa.Table:
        sl = slice(cuts[j], cuts[j + 1])
        return _batch_table(pool, anchors[sl], tuple(x[sl] for x in rec),
                            [p[sl] for p in per_scale], scales, keep, hub)

    return thread_map(run, range(threads), threads)


def _recall_only_table(anchors: np.ndarray, pool: Store, rec: tuple, keep: int) -> pa.Table:
    """Rows for one batch without Stage II: each anchor's Stage I list, deduplicated."""
    cand, rscore, prank, lrank = rec
    # Stage I order with the pads moved last (a stable sort keeps the order of the rest)
    order = np.argsort(cand < 0, axis=1, kind="stable")
    r, j, place = batch_dedup(order, pool.sample_episode[np.maximum(cand, 0)],
                              (cand >= 0).sum(axis=1), keep)
    p = order[r, j]
    return _table({"anchor": anchors[r], "sample": cand[r, p], "recall_rank": place,
                   "recall_score": rscore[r, p], "pose_rank": prank[r, p],
                   "lang_rank": lrank[r, p]})


def _table(cols: dict[str, np.ndarray]) -> pa.Table:
    """A batch table: integer columns as int64, float columns as float64."""
    return pa.table({k: np.asarray(v, np.float64 if np.asarray(v).dtype.kind == "f"
                                   else np.int64) for k, v in cols.items()})


RANK_BATCH = 512
"""Anchors whose Stage II features are held at once (about 1 GB for 512 × 1000 candidates)."""


def _search(robot: Store, recall: Recall, anchors: np.ndarray) -> tuple:
    # one search for the whole batch: the index is scanned once per batch, not per anchor
    desc = pose_descriptors(robot, anchors, fingers=recall.fingers)
    return recall.search(desc, robot.sample_instruction(anchors), robot.embeddings)


def _local_distances(pool: Store, cfg: MineConfig, fingers: np.ndarray | None) -> Callable:
    """Stage II's ``distances(a_feats, cand)`` in this process (:func:`ranked_table`)."""
    threads = cfg.threads or default_workers()

    def distances(a_feats: list, cand: np.ndarray) -> list:
        uniq, rows = distinct_candidates(cand)
        c_feat = motion_features(pool, uniq, cfg.normalize_fingers, threads=threads,
                                 fingers=fingers, finger_motion=cfg.finger_motion)
        return [candidate_distances(a, cand, rows, c_feat, threads=threads,
                                    relative=cfg.relative_distances) for a in a_feats]

    return distances


def stage12(robot: Store, cfg: MineConfig, search: Callable, distances: Callable,
            fingers: np.ndarray | None) -> Callable:
    """``ids -> (cand, per_scale)``: Stage I's lists and Stage II's distances of anchors
    ``ids``, unranked (:func:`simdex.cascade.hubs.hub_pass`)."""
    rates = time_scales_of(robot, cfg)

    def run(ids: np.ndarray) -> tuple:
        cand = search(ids)[0]
        a_feats = [motion_features(robot, ids, cfg.normalize_fingers, fingers=fingers,
                                   time_scale=r, finger_motion=cfg.finger_motion) for r in rates]
        return cand, distances(a_feats, cand)

    return run


def _run_batch(robot: Store, pool: Store, recall: Recall, anchors: np.ndarray, cfg: MineConfig,
               meter: _Meter, hub=None) -> pa.Table:
    with meter("recall"):
        rec = _search(robot, recall, anchors)
    if "rank" not in cfg.stages:
        return _recall_only_table(anchors, pool, rec, cfg.keep)
    table = ranked_table(robot, pool, anchors, rec, cfg, meter,
                         _local_distances(pool, cfg, recall.fingers), recall.fingers, hub)
    if pages.enabled():  # Stage II's pool pages, done with (a measurement switch)
        pages.release(pool)
    return table


PROCESS_MIN_ANCHORS = 8192
PROCESS_MIN_POOL = 1_000_000
"""A run mines on worker processes (:class:`_BatchProcesses`) when it has at least this many
anchors left to mine against a pool of at least this many samples, and its Stage I index is
persisted (workers memory-map it): then the workers' start, about 10 s, is a small share of
the run. Smaller runs use threads in this process."""


def _use_processes(cfg: MineConfig, ix_dir: Path | None, pool: Store, n_anchors: int,
                   workers: int) -> bool:
    import multiprocessing as mp

    return (workers > 1 and n_anchors >= PROCESS_MIN_ANCHORS
            and pool.n_samples >= PROCESS_MIN_POOL
            and (ix_dir is not None or not cfg.recall.use_pose)
            and not mp.current_process().daemon)  # a daemon may not start processes


PART = 1024
"""Consecutive anchors a worker mines at a time (two of Stage I's sub-runs and two of Stage II's
blocks): a batch's parts go to whichever worker is free, so an uneven part (bimanual anchors
cost more) does not leave the other idle."""

_WORKER: dict = {}


def _worker_init(robot_cls: type, robot_path: str, pool_cls: type, pool_path: str,
                 cfg: MineConfig, ix_dir: str | None, parent: int) -> None:
    """A batch worker's state: the stores opened as the parent opened them (the robot through
    its alignment where the run applies it) and Stage I with the persisted index loaded."""
    from simdex.engines.local import die_with_parent
    from simdex.robot.store import RobotStore

    die_with_parent(parent)
    robot = robot_cls.open(robot_path, verify=False)
    if cfg.align and isinstance(robot, RobotStore):  # as _aligned: itself without one
        robot = robot.aligned()
    pool = pool_cls.open(pool_path, verify=False)
    pages.advise_random(pool)
    one = replace(cfg, threads=1)
    recall = Recall(cfg.recall, fingers=robot_fingers(robot), threads=1).build(
        pool, include=pool_include(pool, cfg), index_dir=ix_dir)
    _WORKER.update(robot=robot, pool=pool, cfg=one, recall=recall)


def _worker_part(anchors: np.ndarray, hub_path: str | None = None
                 ) -> tuple[pa.Table, dict, dict]:
    """Stages I and II of a run of consecutive anchors: its table, its stage times and peaks.
    ``hub_path``: the run's hub correction (``hub.npz``), loaded once per worker."""
    from simdex.cascade.ranking import HubScale

    w, meter = _WORKER, _Meter()
    if hub_path is not None and w.get("hub_path") != hub_path:
        w.update(hub_path=hub_path, hub=HubScale.load(hub_path))
    table = _run_batch(w["robot"], w["pool"], w["recall"], anchors, w["cfg"], meter,
                       w.get("hub") if hub_path else None)
    return table, meter.time, meter.peak, meter.faults


def _worker_stage12(anchors: np.ndarray) -> tuple:
    """:func:`stage12` of anchors in a worker (the hub pass)."""
    w = _WORKER
    f = w["recall"].fingers
    return stage12(w["robot"], w["cfg"], lambda ids: _search(w["robot"], w["recall"], ids),
                   _local_distances(w["pool"], w["cfg"], f), f)(anchors)


class _BatchProcesses:
    """Stages I and II of each batch on ``workers`` processes, in runs of :data:`PART`
    consecutive anchors (consecutive anchors share their probed lists and candidates).

    Threads in one process share the GIL, and Stage I's scan of a list and Stage II's gathers
    are many small numpy calls: on the 32M benchmark pool, 2 threads searched a batch of
    8,192 anchors in 67-76 s, 2 worker processes (one thread each) in 44 s. The workers
    memory-map the same index and stores, so those pages are held once; each keeps its own
    language lists. A part's table is the rows the whole batch would give for its anchors,
    so the concatenated batch is byte for byte the in-process one.
    """

    def __init__(self, robot: Store, pool: Store, cfg: MineConfig, ix_dir: Path | None,
                 workers: int):
        self.args = (type(robot), str(robot.path), type(pool), str(pool.path), cfg,
                     None if ix_dir is None else str(ix_dir), os.getpid())
        self.workers = workers

    def __enter__(self) -> _BatchProcesses:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # spawn, not fork: torch and faiss are not fork-safe
        self.pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                        initializer=_worker_init, initargs=self.args)
        try:  # every worker started, its index loaded, before the first batch is timed
            list(self.pool.map(_worker_ready_wait, range(self.workers)))
        except BaseException:
            self.pool.shutdown(cancel_futures=True)
            raise
        self.last = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(cancel_futures=True)

    def submit(self, anchors: np.ndarray, hub_path: str | None = None) -> list:
        """Queue a batch: its runs of :data:`PART` consecutive anchors, each handed to the
        next free worker (so neither waits on the other, within a batch or between two)."""
        return [self.pool.submit(_worker_part, anchors[i:i + PART], hub_path)
                for i in range(0, len(anchors), PART)]

    def stage12(self, anchors: np.ndarray) -> tuple:
        """:func:`stage12` of anchors, split between the workers; parts in anchor order."""
        parts = list(self.pool.map(_worker_stage12, [anchors[i:i + PART // 4] for i in
                                                     range(0, len(anchors), PART // 4)]))
        width = max(p[0].shape[1] for p in parts)
        cand = np.concatenate([np.pad(c, ((0, 0), (0, width - c.shape[1])), constant_values=-1)
                               for c, _ in parts])
        return cand, [sum((p[1][s] for p in parts), []) for s in range(len(parts[0][1]))]

    def collect(self, futures: list, meter: _Meter) -> pa.Table:
        """A queued batch's table, once its parts are done. The wall time since the last batch
        was collected is shared out between Stages I and II in the proportion of the workers'
        own times; each stage's peak is the largest worker's."""
        got = [f.result() for f in futures]
        now = time.perf_counter()
        wall, self.last = now - self.last, now
        spent: dict[str, float] = {}
        for _, times, peaks, faults in got:
            for k, v in times.items():
                spent[k] = spent.get(k, 0.0) + v
            for k, v in peaks.items():
                meter.peak[k] = max(meter.peak.get(k, 0), v)
            for k, v in faults.items():  # the workers' faults, summed
                meter.add_faults(k, v)
        total = sum(spent.values()) or 1.0
        for k, v in spent.items():
            meter.time[k] = meter.time.get(k, 0.0) + wall * v / total
        return pa.concat_tables([tab for tab, _, _, _ in got])


def _worker_ready_wait(_: int) -> int:
    """A started worker's state size (after its initializer). It holds the worker a moment, so
    that every worker of the pool starts, not one doing all."""
    time.sleep(0.2)
    return len(_WORKER)


def ranked_table(robot: Store, pool: Store, anchors: np.ndarray, rec: tuple, cfg: MineConfig,
                 meter: _Meter, distances: Callable[..., list],
                 fingers: np.ndarray | None = None, hub=None) -> pa.Table:
    """Stage II of a batch in parts of :data:`RANK_BATCH` anchors, as the batch's table.

    ``distances(anchor_features, cand)`` returns, per time scale of ``anchor_features`` and per
    anchor, ``(pos, dist (4, k))`` for its Stage I candidates ``cand (a, K)``
    (:func:`simdex.cascade.ranking.candidate_distances`; the Ray engine computes them next to
    the data). Each candidate keeps its best time scale; ``hub`` corrects the distances
    (:func:`simdex.cascade.hubs.hub_pass`).
    """
    tables = []
    rates = time_scales_of(robot, cfg)
    scales = np.asarray(rates)
    for i in range(0, len(anchors), RANK_BATCH):
        part = tuple(x[i:i + RANK_BATCH] for x in rec)
        ids = anchors[i:i + RANK_BATCH]
        with meter("rank"):
            a_feats = [motion_features(robot, ids, cfg.normalize_fingers, fingers=fingers,
                                       time_scale=r, finger_motion=cfg.finger_motion)
                       for r in rates]
            per_scale = distances(a_feats, part[0])
            tables += _batch_tables(pool, ids, part, per_scale, scales, cfg.keep,
                                    cfg.threads or default_workers(), hub)
    return pa.concat_tables(tables)


def time_scales_of(robot: Store, cfg: MineConfig) -> tuple[float, ...]:
    """The rates Stage II compares anchors at: ``cfg.time_scales``, or for "auto" those of the
    robot store's speed ratio (``(1.0,)`` without an alignment, or with ``align`` off)."""
    if cfg.time_scales != "auto":
        return tuple(cfg.time_scales)
    from simdex.robot.align import suggested_time_scales
    from simdex.robot.store import RobotStore

    a = robot.alignment if cfg.align and isinstance(robot, RobotStore) else None
    return (1.0,) if a is None else suggested_time_scales(a.speed_ratio)


def _result_config(config: dict) -> dict:
    """The settings that change a run's results: all but ``threads`` (speed only, so a resumed
    or repeated run may use another count) and ``allow_stale_align`` (it only lets a run start;
    the alignment applied is in ``inputs.robot``). A setting added since ``config`` was
    recorded reads as its default, which is what that run used."""
    config = {**MineConfig().to_dict(), **config}
    return {k: v for k, v in config.items() if k not in ("threads", "allow_stale_align")}


def prepare_run(robot: str | Path | Store, pool: str | Path | Store, out: str | Path,
                cfg: MineConfig) -> tuple[Store, Store, Path, dict, dict | None]:
    """Open the stores and the run directory; keep finished batches only if they were made
    from the same inputs and config (else start over). Returns (robot, pool, out, inputs,
    finished): ``finished`` is the ``run.json`` of a finished run with the same inputs and
    config (nothing left to do), else None. A finished run of another config stays in place,
    readable, until the new one replaces it (:func:`finish_run`)."""
    from simdex.cascade.run import Run
    from simdex.pool import Pool
    from simdex.robot.store import RobotStore

    robot = robot if isinstance(robot, Store) else RobotStore.open(robot)
    pool = pool if isinstance(pool, Store) else Pool.open(pool)
    if pool.n_samples == 0:
        raise SimdexError(f"{pool.path}: the pool has no samples (stopped)")
    pages.advise_random(pool)
    out = Path(out)
    work = out / "_work"
    inputs = {"robot": {"path": str(robot.path.resolve()), "sha256": store_checksum(robot)},
              "pool": {"path": str(pool.path.resolve()), "sha256": store_checksum(pool)}}
    robot, inputs["robot"]["aligned_to"] = _aligned(robot, pool, inputs["pool"], cfg)
    ident = json.loads(json.dumps({"config": _result_config(cfg.to_dict()), "inputs": inputs}))
    if (out / "run.json").exists() and not work.exists():
        try:
            info = Run.open(out).info
            same = (_result_config(info.get("config", {})) == ident["config"]
                    and info.get("inputs") == inputs)
        except SimdexError as e:
            log.warning("%s: the finished run there is unreadable (%s); mining again", out, e)
            same = False
        if same:
            log.info("%s: already mined with these inputs and settings", out)
            return robot, pool, out, inputs, info
    if work.exists() and (not (work / "ident.json").exists()
                          or _same_ident(read_json(work / "ident.json")) != ident):
        log.info("%s: earlier work used other inputs or settings; starting over", out)
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    atomic_write_json(work / "ident.json", ident)
    return robot, pool, out, inputs, None


def _same_ident(ident: dict) -> dict:
    """A recorded ``ident.json`` read as now (its config through :func:`_result_config`)."""
    return {**ident, "config": _result_config(ident.get("config", {}))}


def _aligned(robot: Store, pool: Store, pool_id: dict, cfg: MineConfig
             ) -> tuple[Store, str | None]:
    """The robot store as the cascade reads it, and the pool its alignment was fitted to (None:
    not aligned). An alignment fitted to another pool, or to this one before it changed (its
    checksum differs: grown, rebuilt), refuses to mine unless ``cfg.allow_stale_align``."""
    from simdex.robot.store import RobotStore

    if not (cfg.align and isinstance(robot, RobotStore)):
        return robot, None
    a = robot.alignment
    if a is None:
        return robot, None
    fitted, here = a.pool.get("sha256"), pool_id["sha256"]
    if fitted != here:
        was = a.pool.get("path", "?")
        now = (f"this pool changed since (grown or rebuilt; checksum now {here[:12]})"
               if was == pool_id.get("path") else
               f"this pool ({pool.path}, checksum {here[:12]}) differs")
        line = (f"{robot.path}: the alignment was fitted on pool {was} (checksum "
                f"{str(fitted)[:12]}); {now}: re-run `simdex robot align {robot.path} --pool "
                f"{pool.path}` or pass `--no-align`")
        if not cfg.allow_stale_align:
            raise SimdexError(f"{line} (or --allow-stale-align to apply it anyway)")
        log.warning("%s; applied anyway (--allow-stale-align)", line)
    return robot.aligned(), a.pool.get("path")


def publish_run(out: Path, tables: dict[str, pa.Table | None], run: dict) -> dict:
    """Write a run's tables and ``run.json`` so that a reader sees the old run or the new one:
    the tables are written under ``_work/``, ``run.json`` (the completion marker) is removed,
    the tables are moved into place, and the new ``run.json`` lists their sizes and sha256."""
    out = Path(out)
    work = out / "_work"
    work.mkdir(parents=True, exist_ok=True)
    for name, table in tables.items():
        if table is not None:  # None: already written to _work/<name> (streamed)
            atomic_write_parquet(work / name, table)
    files = {name: {"bytes": (work / name).stat().st_size, "sha256": sha256_file(work / name)}
             for name in tables}
    (out / "run.json").unlink(missing_ok=True)
    for name in ("candidates.parquet", "mined.parquet"):
        if name not in tables:
            (out / name).unlink(missing_ok=True)  # a stale table of an earlier kind of run
    for name in tables:
        (work / name).replace(out / name)
    run = write_sealed(out / "run.json", {**run, "files": files})
    shutil.rmtree(work, ignore_errors=True)
    return run


def finish_run(robot: Store, pool: Store, out: Path, cfg: MineConfig, inputs: dict,
               anchors: np.ndarray, n_batches: int, recall: Recall, index_kind: str,
               meter: _Meter, progress: Progress | None = None, extra: dict | None = None,
               engine=None) -> dict:
    """Stage III over the finished batches, the run tables and ``run.json``; returns the latter.

    ``engine`` computes Stage III's descriptors (:func:`simdex.cascade.rerank.rerank_table`;
    None: local processes, ``cfg.threads`` of them, all cores at 0)."""
    work = out / "_work"
    files = [work / f"batch-{b:06d}.parquet" for b in range(n_batches)]
    rows = sum(pq.read_metadata(f).num_rows for f in files)
    if "rerank" not in cfg.stages and rows > STREAM_FINISH_ROWS and _batches_in_order(
            robot, anchors, cfg.batch):
        return _finish_streamed(robot, pool, out, cfg, inputs, anchors, files, recall,
                                index_kind, meter, extra)
    table = pa.concat_tables([pq.read_table(f) for f in files])
    if "rerank" in cfg.stages:
        from simdex.cascade.rerank import rerank_table

        with meter("rerank"):
            if engine is None:
                from simdex.engines.local import LocalEngine

                engine = LocalEngine(cfg.threads or None)
            table = rerank_table(table, robot, pool, cfg, work, progress, engine)
    from simdex.cascade.run import candidates_table, final_stage, mined_table

    stage = final_stage(table)
    chosen, sel = _select(table.column("anchor").to_numpy(), table.column("sample").to_numpy(),
                          table.column(f"{stage}_rank").to_numpy(), pool, recall, cfg, out)
    table = table.append_column("mined", pa.array(chosen, pa.bool_()))
    cands = candidates_table(table, robot, pool, cfg)
    mined = mined_table(table, pool, cfg)
    return publish_run(out, {"candidates.parquet": cands, "mined.parquet": mined}, _run_record(
        robot, pool, cfg, inputs, anchors, recall, index_kind, meter, extra, sel,
        cands.num_rows, mined.num_rows, table.schema.metadata or {}))


def _select(a_col: np.ndarray, s_col: np.ndarray, rank: np.ndarray, pool: Store,
            recall: Recall, cfg: MineConfig, out: Path) -> tuple[np.ndarray, dict]:
    """The mined flags of the final-stage rows ``(m,)`` (anchor, sample, rank each) and what
    ``run.json`` says of them: ``hubs`` (the lists' hubness before and after the cap),
    ``united`` and ``subset_cap``."""
    from simdex.cascade.hubs import hub_cap, hubness
    from simdex.cascade.run import select_mined

    n_anchors = int(len(np.unique(a_col)))
    cap = hub_cap(cfg.max_anchor_share, n_anchors)
    subset_cap = cfg.subset_cap(pool.n_samples)
    # beyond the subset cap every row of the samples left out is unflagged, so
    # candidates.parquet and mined.parquet agree
    chosen, united = select_mined(a_col, s_col, rank, cfg.per_anchor, cap, subset_cap)
    if subset_cap is not None and united > subset_cap:
        log.info("%s: the anchors' lists unite to %d samples; the mined subset keeps the "
                 "best-ranked %d (%.1f %% of the pool's %d)", out, united, subset_cap,
                 100 * subset_cap / pool.n_samples, pool.n_samples)
    n_items = len(recall.indexed)
    hubs = {"k": cfg.per_anchor, "cap": cap,
            "before": hubness(s_col[rank <= cfg.per_anchor], n_items, n_anchors),
            "after": hubness(s_col[chosen], n_items, n_anchors)}
    if (out / "_work" / "hub.json").exists():  # the correction, and the hubness without it
        hubs["correction"] = read_json(out / "_work" / "hub.json")
    return chosen, {"hubs": hubs, "united": united, "subset_cap": subset_cap}


STREAM_FINISH_ROWS = 4_000_000
"""Above this many Stage I + II rows, :func:`finish_run` reads the batches twice instead of
holding them all (:func:`_finish_streamed`): a 1.33M-anchor run has 27M rows, 53M candidate
rows, and held whole they were killed for memory inside 8 GiB."""


def _batches_in_order(robot: Store, anchors: np.ndarray, batch: int) -> bool:
    """Whether every batch of ``anchors`` (consecutive runs of ``batch``, as
    :func:`anchor_batches` cuts them) comes after the previous one in (episode, frame) order,
    so the candidates sorted batch by batch are the candidates sorted whole."""
    key = (robot.sample_episode[anchors].astype(np.int64) << 32) | np.asarray(
        robot.sample_frame(anchors), np.int64)
    starts = np.arange(0, len(key), batch)
    lo, hi = np.minimum.reduceat(key, starts), np.maximum.reduceat(key, starts)
    return bool(np.all(lo[1:] > hi[:-1]))


def _finish_streamed(robot: Store, pool: Store, out: Path, cfg: MineConfig, inputs: dict,
                     anchors: np.ndarray, files: list[Path], recall: Recall, index_kind: str,
                     meter: _Meter, extra: dict | None) -> dict:
    """:func:`finish_run` without Stage III, in bounded memory: the mined flags from three
    columns of every batch, then ``candidates.parquet`` written batch by batch (the same rows
    in the same order as the whole-table path)."""
    from simdex.cascade.run import candidates_table, final_stage, mined_table
    from simdex.io import atomic_write_parquet_parts

    schema = pq.read_schema(files[0])
    stage = final_stage(schema.empty_table())
    cols = [pq.read_table(f, columns=["anchor", "sample", f"{stage}_rank"]) for f in files]
    a_col = np.concatenate([t.column(0).to_numpy() for t in cols])
    s_col = np.concatenate([t.column(1).to_numpy() for t in cols])
    rank = np.concatenate([t.column(2).to_numpy() for t in cols])
    del cols
    chosen, sel = _select(a_col, s_col, rank, pool, recall, cfg, out)
    mined = mined_table(pa.table({"anchor": a_col, "sample": s_col, f"{stage}_rank": rank,
                                  "mined": pa.array(chosen, pa.bool_())}), pool, cfg)
    del a_col, s_col, rank
    n_cands = [0]

    def parts():
        lo = 0
        for f in files:
            t = pq.read_table(f)
            t = t.append_column("mined", pa.array(chosen[lo:lo + t.num_rows], pa.bool_()))
            lo += t.num_rows
            c = candidates_table(t, robot, pool, cfg)
            n_cands[0] += c.num_rows
            yield c

    atomic_write_parquet_parts(out / "_work" / "candidates.parquet", parts())
    return publish_run(out, {"candidates.parquet": None, "mined.parquet": mined}, _run_record(
        robot, pool, cfg, inputs, anchors, recall, index_kind, meter, extra, sel,
        n_cands[0], mined.num_rows, schema.metadata or {}))


def _run_record(robot: Store, pool: Store, cfg: MineConfig, inputs: dict, anchors: np.ndarray,
                recall: Recall, index_kind: str, meter: _Meter, extra: dict | None, sel: dict,
                candidate_rows: int, mined_rows: int, meta: dict) -> dict:
    """A mining run's ``run.json`` (before its files are listed and it is sealed); ``sel``:
    :func:`_select`'s account of the mined flags."""
    return {
        "format": "simdex-run", "version": 1, "kind": "mine",
        "config": cfg.to_dict(), "inputs": inputs,
        "recall_index": index_kind,
        "index_status": getattr(recall, "index_status", "memory"),
        "time_scales": list(time_scales_of(robot, cfg)) if "rank" in cfg.stages else [1.0],
        "counts": {"anchors": int(len(anchors)), "robot_episodes": robot.n_episodes,
                   "pool_samples": pool.n_samples, "pool_indexed": int(len(recall.indexed)),
                   "candidate_rows": candidate_rows, "mined": mined_rows},
        "idle": idle_counts(robot, pool, cfg),
        "hubness": sel["hubs"],
        "subset": {"united": sel["united"], "cap": sel["subset_cap"], "kept": mined_rows,
                   "pool_share": mined_rows / max(pool.n_samples, 1)},
        "flagged_videos": json.loads(meta.get(b"flagged_videos", b"{}")),
        "flow_cache": json.loads(meta.get(b"flow_cache", b"null")),
        "time_s": {k: round(v, 3) for k, v in meter.time.items()},
        "peak_rss_bytes": meter.peak,
        "page_faults": {k: {"minor": v[0], "major": v[1]} for k, v in meter.faults.items()},
        **(extra or {}),
    }


def mine(robot: str | Path | Store, pool: str | Path | Store, out: str | Path,
         config: MineConfig | None = None, progress: Progress | None = None,
         overwrite: bool = False, index_dir: str | Path | None = "pool",
         rebuild_index: bool = False) -> dict:
    """Run the cascade for every anchor of ``robot`` against ``pool``; returns ``run.json``.

    Resumes a killed run with the same inputs and config, and returns a finished one as it is;
    a different config starts over, and the finished run stays readable until it is replaced.
    ``out`` is locked while mining; a directory holding anything but a run is refused unless
    ``overwrite``.

    ``index_dir``: where Stage I's pose indexes are kept between runs
    (:mod:`simdex.cascade.index_cache`): "pool" (the default) is ``<pool>/indexes``, None
    builds them in memory every time; ``rebuild_index`` builds them anew even if a valid set
    is there. Neither changes a result.
    """
    from simdex.outdir import claim

    with claim(out, "run", overwrite):
        return _mine(robot, pool, out, config or MineConfig(), progress, index_dir,
                     rebuild_index)


def resolve_index_dir(pool: Store, index_dir: str | Path | None) -> Path | None:
    """``mine``'s ``index_dir`` as a directory: "pool" is ``<pool>/indexes``."""
    if index_dir is None:
        return None
    return pool.path / "indexes" if str(index_dir) == "pool" else Path(index_dir)


def _mine(robot, pool, out, cfg: MineConfig, progress: Progress | None,
          index_dir: str | Path | None = "pool", rebuild_index: bool = False) -> dict:
    robot, pool, out, inputs, finished = prepare_run(robot, pool, out, cfg)
    if finished is not None:
        return finished
    work = out / "_work"
    meter = _Meter()
    anchors, batches = anchor_batches(robot, cfg)
    ix_dir = resolve_index_dir(pool, index_dir)
    todo = [b for b in range(len(batches))
            if not (work / f"batch-{b:06d}.parquet").exists()]
    workers = cfg.threads or default_workers()
    procs = _use_processes(cfg, ix_dir, pool, sum(len(batches[b]) for b in todo), workers)
    with meter("index"):
        recall = Recall(cfg.recall, fingers=robot_fingers(robot), threads=workers).build(
            pool, include=pool_include(pool, cfg), index_dir=ix_dir,
            rebuild_index=rebuild_index, language=not procs)
    with contextlib.ExitStack() as stack:
        runner = None
        if procs:
            with meter("workers"):
                try:  # the workers start (and load the index) here
                    runner = stack.enter_context(
                        _BatchProcesses(robot, pool, cfg, ix_dir, workers))
                except BrokenProcessPool:
                    log.warning("%s: the worker processes did not start (a script that calls "
                                "simdex.mine outside `if __name__ == \"__main__\":` is re-run "
                                "by each one); mining on threads in this process", out)
        hub = None
        if todo:
            from simdex.cascade.hubs import hub_pass

            run12 = runner.stage12 if runner else stage12(
                robot, cfg, lambda ids: _search(robot, recall, ids),
                _local_distances(pool, cfg, recall.fingers), recall.fingers)
            with meter("hub"):
                hub = hub_pass(anchors, cfg, run12, pool.sample_episode, len(recall.indexed),
                               work)
        hub_path = str(work / "hub.npz") if hub is not None else None
        # with workers, every batch is queued at once and written as soon as its parts are done
        queued = {b: runner.submit(batches[b], hub_path) for b in todo} if runner else {}
        for b, ids in enumerate(batches):
            path = work / f"batch-{b:06d}.parquet"
            if not path.exists():
                table = (runner.collect(queued.pop(b), meter) if runner
                         else _run_batch(robot, pool, recall, ids, cfg, meter, hub))
                atomic_write_parquet(path, table)
            if progress:
                progress("recall+rank", b + 1, len(batches))
    return finish_run(robot, pool, out, cfg, inputs, anchors, len(batches), recall,
                      recall.index_kind, meter, progress)


def with_stages(cfg: MineConfig, stages: tuple[str, ...], **recall_changes) -> MineConfig:
    """A copy of ``cfg`` with other stages or recall settings (for ablations)."""
    return replace(cfg, stages=stages, recall=replace(cfg.recall, **recall_changes))


def unranked_table(pool: Store, samples: np.ndarray):
    """Pool ``samples`` (n,) int64, sorted, as a table in the mined schema with no ranking
    (``best_rank`` and ``n_anchors`` 0, ``score`` 0.0): a random or otherwise drawn stream."""
    s = np.asarray(samples, np.int64)
    ep = pool.sample_episode[s]
    n = len(s)
    return pa.table({
        "sample": pa.array(s, pa.int64()),
        "episode": pa.array(ep.astype(np.int32), pa.int32()),
        "start_frame": pa.array(pool.sample_frame(s).astype(np.int32), pa.int32()),
        "task": pa.array(pool.column("task")[ep].tolist() if n else [], pa.string()),
        "best_rank": pa.array(np.zeros(n, np.int32), pa.int32()),
        "n_anchors": pa.array(np.zeros(n, np.int32), pa.int32()),
        "score": pa.array(np.zeros(n), pa.float64()),
    })


def sample_random(pool: str | Path | Store, count: int, seed: int, out: str | Path,
                  overwrite: bool = False) -> dict:
    """The equal-size random baseline: ``count`` pool samples (with a valid hand), seeded.

    Writes ``mined.parquet`` in the mined schema (``best_rank`` and ``n_anchors`` are 0,
    ``score`` 0.0) and ``run.json``; returns the latter.
    """
    from simdex.outdir import claim
    from simdex.pool import Pool

    check_int("count", count, minimum=0)
    check_int("seed", seed, minimum=0)
    pool = pool if isinstance(pool, Store) else Pool.open(pool)
    valid = np.flatnonzero(np.asarray(pool.sample_valid) > 0)
    if count > len(valid):
        raise SimdexError(f"{pool.path}: cannot draw {count} of {len(valid)} valid samples")
    rng = np.random.default_rng(seed)
    s = np.sort(rng.choice(valid, count, replace=False)).astype(np.int64)
    table = unranked_table(pool, s)
    n = len(s)
    out = Path(out)
    run = {"format": "simdex-run", "version": 1, "kind": "random", "config": {
        "count": count, "seed": seed},
        "inputs": {"pool": {"path": str(pool.path.resolve()), "sha256": store_checksum(pool)}},
        "counts": {"mined": n, "pool_samples": pool.n_samples}}
    with claim(out, "run", overwrite):
        return publish_run(out, {"mined.parquet": table}, run)
