"""Stage III inside a mining run: flow descriptors for every kept (anchor, candidate) pair.

Descriptors come from :class:`simdex.cascade.flow.DescriptorCache`, one decode and flow pass per
video however many anchors ask for its windows. Videos whose windows are all cached are read
here; the others are units of work of the run's engine (:func:`video_descriptors`, one video
each: the local process pool, or Ray tasks with ``simdex.cascade.mine_ray``), all writing the
same on-disk cache, so the descriptors, and the run, do not depend on the engine.

Each anchor's Stage II list (``rerank_k`` long) is re-ordered by
:func:`simdex.cascade.flow.rerank_order`: candidates verified by flow (video on both sides, not
static) take the positions held by verified candidates, in the order of Stage II's rank fused
with flow similarity's; the others keep their Stage II position and are marked ``no_video``.
A video that cannot be read is logged, treated as "no video" and listed in
``run.json`` (``flagged_videos``), never fatal.
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa

from simdex.errors import InputError
from simdex.store import Store

log = logging.getLogger(__name__)


def _video_of(store: Store, episode: int) -> tuple[Path | None, int]:
    """(video file, frame offset of the episode in it), or (None, 0) without video."""
    rel = store.episodes.column("video")[episode].as_py()
    if not rel:
        return None, 0
    meta = json.loads(store.episodes.column("metadata")[episode].as_py() or "{}")
    offset = int(round(float(meta.get("video_from", 0.0) or 0.0) * 30.0))
    return Path(store.manifest.get("source_root", "")) / rel, offset


def _any_video(store: Store, samples: np.ndarray) -> bool:
    """Whether any of these samples' episodes has a video (no file is opened)."""
    has = np.asarray(store.column("has_video"), dtype=bool)
    return bool(len(samples)) and bool(has[store.sample_episode[np.unique(samples)]].any())


def video_descriptors(job: dict) -> dict:
    """One unit of Stage III work: the descriptors of some windows of one video.

    Parameters
    ----------
    job : dict
        ``cache`` (the cache folder), ``flow`` (FlowConfig fields), ``path`` (the video),
        ``starts`` (int list, frame indices in it).

    Returns
    -------
    dict
        ``desc`` float32 (k, D) or None, ``reason`` (why None), and the cache's counters
        ``computed``, ``decoded``, ``pairs``.
    """
    from simdex.cascade.flow import DescriptorCache, FlowConfig

    cache = DescriptorCache(job["cache"], FlowConfig(**job["flow"]))
    try:
        desc, reason = cache.descriptors(job["path"], np.asarray(job["starts"], np.int64)), ""
    except InputError as e:
        desc, reason = None, e.reason
    return {"desc": desc, "reason": reason, "computed": cache.computed,
            "decoded": cache.decoded, "pairs": cache.pairs}


def _jobs(store: Store, samples: np.ndarray
          ) -> tuple[dict[int, None], list[tuple[str, list, list]]]:
    """Samples without video, and per video file (sorted by path) its samples and their
    window starts in the file (episodes sharing one file, as LeRobot's do, are one unit)."""
    by_video: dict[Path, list[tuple[int, int]]] = defaultdict(list)
    none: dict[int, None] = {}
    for s in np.unique(samples):
        ep = int(store.sample_episode[s])
        path, offset = _video_of(store, ep)
        if path is None:
            none[int(s)] = None
        else:
            by_video[path].append((int(s), int(store.sample_frame(np.array([s]))[0]) + offset))
    jobs = [(str(path), [s for s, _ in v], [t for _, t in v])
            for path, v in sorted(by_video.items(), key=lambda kv: str(kv[0]))]
    return none, jobs


def descriptors_of(stores: list[tuple[Store, np.ndarray]], cache_dir: Path, flow: dict,
                   engine=None, progress=None) -> tuple[list[dict], dict[str, str], dict]:
    """Descriptor (or None) of each distinct sample of each store, one unit per video.

    Parameters
    ----------
    stores : (store, sample ids) pairs (the robot's anchors, the pool's candidates)
    cache_dir : the shared descriptor cache
    flow : FlowConfig fields
    engine : runs the videos with missing pairs (``map`` as
        :class:`simdex.engines.local.LocalEngine`'s); None: in this process
    progress : called as ``progress("flow", done, total)`` per video computed

    Returns
    -------
    (per store {sample: float32 (D,) or None}, {video: reason} of unreadable videos, counters
    ``videos``, ``videos_computed``, ``computed``, ``decoded``, ``pairs``)
    """
    from simdex.cascade.flow import DescriptorCache, FlowConfig

    cache = DescriptorCache(cache_dir, FlowConfig(**flow))
    outs, units, todo = [], [], []
    for store, samples in stores:
        none, jobs = _jobs(store, samples)
        outs.append(dict(none))
        units += [(len(outs) - 1, ss, {"cache": str(cache_dir), "flow": flow, "path": p,
                                       "starts": st}) for p, ss, st in jobs]
    results: list[dict | None] = [None] * len(units)
    for i, (_, _, job) in enumerate(units):
        if cache.cached(job["path"], job["starts"]):  # read here: no unit to ship
            results[i] = video_descriptors(job)
        else:
            todo.append(i)
    done = [0]

    def tick(k: int) -> None:
        done[0] += k
        if progress:
            progress("flow", done[0], len(todo))

    jobs = [units[i][2] for i in todo]
    if engine is None or len(jobs) <= 1:
        computed = []
        for job in jobs:
            computed.append(video_descriptors(job))
            tick(1)
    else:
        computed = engine.map(video_descriptors, jobs, progress=tick)
    for i, r in zip(todo, computed, strict=True):
        results[i] = r
    flagged: dict[str, str] = {}
    stats = {"videos": len(units), "videos_computed": len(todo), "computed": 0, "decoded": 0,
             "pairs": 0}
    for (k, ss, job), r in zip(units, results, strict=True):
        for name in ("computed", "decoded", "pairs"):
            stats[name] += int(r[name])
        if r["desc"] is None:
            log.warning("no flow for %s: %s", job["path"], r["reason"])
            flagged[job["path"]] = r["reason"]
        for j, s in enumerate(ss):
            outs[k][s] = None if r["desc"] is None else r["desc"][j]
    return outs, flagged, stats


def rerank_table(table: pa.Table, robot: Store, pool: Store, cfg, work: Path,
                 progress=None, engine=None) -> pa.Table:
    """Add ``rerank_rank``, ``rerank_score`` and ``no_video`` to the kept candidate rows.

    ``engine`` computes the descriptors of videos not yet cached (see :func:`descriptors_of`;
    None: in this process). The run layer passes its engine.
    """
    from dataclasses import asdict

    from simdex.cascade.flow import FlowConfig, rerank, rerank_order

    flow_cfg = FlowConfig(**(cfg.flow or {}))
    anchor = table.column("anchor").to_numpy()
    sample = table.column("sample").to_numpy()
    stage2 = table.column("rank_rank").to_numpy()
    lacking = [name for name, store, ids in (("robot store's anchors", robot, anchor),
                                              ("pool's candidates", pool, sample))
               if not _any_video(store, ids)]
    if lacking:  # no pair can have video on both sides: flow would verify nothing
        log.warning("Stage III skipped: the %s have no video (Stage II's order kept, every row "
                    "no_video)", " and the ".join(lacking))
        a_desc, c_desc = dict.fromkeys(anchor.tolist()), dict.fromkeys(sample.tolist())
        flagged, counts = {}, {"videos": 0, "computed": 0, "decoded": 0, "pairs": 0}
    else:
        (a_desc, c_desc), flagged, counts = descriptors_of(
            [(robot, anchor), (pool, sample)], work.parent / "flow_cache", asdict(flow_cfg),
            engine, progress)
    rr = np.zeros(len(anchor), np.int32)
    score = np.full(len(anchor), np.nan)
    starts = np.flatnonzero(np.r_[True, anchor[1:] != anchor[:-1]])
    bounds = np.r_[starts, len(anchor)]
    dim = flow_cfg.dim
    for j, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        ad = a_desc[int(anchor[a])]
        cd = [c_desc[int(s)] for s in sample[a:b]]
        has = np.array([d is not None for d in cd])
        if ad is None or not has.any():
            s = np.full(b - a, np.nan)
        else:
            mat = np.stack([d if d is not None else np.zeros(dim, np.float32) for d in cd])
            s = rerank(ad, mat, has)
        order = rerank_order(stage2[a:b], s, cfg.rerank_weight)
        rr[a + order] = np.arange(1, b - a + 1)
        score[a:b] = s
        if progress and (j % 64 == 0 or j == len(starts) - 1):
            progress("rerank", j + 1, len(starts))
    table = table.append_column("rerank_rank", pa.array(rr, pa.int32()))
    table = table.append_column("rerank_score", pa.array(score, pa.float64()))
    table = table.append_column("no_video", pa.array(np.isnan(score), pa.bool_()))
    windows = sum(d is not None for d in a_desc.values()) + sum(
        d is not None for d in c_desc.values())
    stats = {"windows": int(windows), "computed": counts["computed"],
             "videos": counts["videos"], "videos_decoded": counts["decoded"],
             "pairs_computed": counts["pairs"],
             "hit_rate": round(1 - counts["computed"] / windows, 4) if windows else None}
    if lacking:
        stats["skipped"] = f"no video: {' and '.join(lacking)}"
    table = table.replace_schema_metadata({"flagged_videos": json.dumps(flagged, sort_keys=True),
                                           "flow_cache": json.dumps(stats, sort_keys=True)})
    return table
