"""Stage III inside a mining run: flow descriptors for every kept (anchor, candidate) pair.

Descriptors come from :class:`simdex.cascade.flow.DescriptorCache`, one decode per video however
many anchors ask for its windows. Each anchor's Stage II list (``rerank_k`` long) is re-ordered by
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


def _descriptors(store: Store, samples: np.ndarray, cache, flagged: dict[str, str]
                 ) -> dict[int, np.ndarray | None]:
    """Descriptor (or None) of each distinct sample, one cache call per video."""
    by_video: dict[tuple[Path, int], list[int]] = defaultdict(list)
    out: dict[int, np.ndarray | None] = {}
    for s in np.unique(samples):
        ep = int(store.sample_episode[s])
        path, offset = _video_of(store, ep)
        if path is None:
            out[int(s)] = None
        else:
            by_video[(path, offset)].append(int(s))
    for (path, offset), ss in sorted(by_video.items(), key=lambda kv: str(kv[0])):
        starts = store.sample_frame(np.array(ss)) + offset
        try:
            desc = cache.descriptors(path, starts)
        except InputError as e:
            log.warning("no flow for %s: %s", path, e.reason)
            flagged[str(path)] = e.reason
            desc = [None] * len(ss)
        for s, d in zip(ss, desc, strict=True):
            out[s] = d
    return out


def rerank_table(table: pa.Table, robot: Store, pool: Store, cfg, work: Path,
                 progress=None) -> pa.Table:
    """Add ``rerank_rank``, ``rerank_score`` and ``no_video`` to the kept candidate rows."""
    from simdex.cascade.flow import DescriptorCache, FlowConfig, rerank, rerank_order

    flow_cfg = FlowConfig(**(cfg.flow or {}))
    cache = DescriptorCache(work.parent / "flow_cache", flow_cfg)
    anchor = table.column("anchor").to_numpy()
    sample = table.column("sample").to_numpy()
    stage2 = table.column("rank_rank").to_numpy()
    flagged: dict[str, str] = {}
    a_desc = _descriptors(robot, anchor, cache, flagged)
    c_desc = _descriptors(pool, sample, cache, flagged)
    rr = np.zeros(len(anchor), np.int32)
    score = np.full(len(anchor), np.nan)
    starts = np.flatnonzero(np.r_[True, anchor[1:] != anchor[:-1]])
    bounds = np.r_[starts, len(anchor)]
    dim = flow_cfg.dim
    for j, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        ad = a_desc[int(anchor[a])]
        cd = [c_desc[int(s)] for s in sample[a:b]]
        has = np.array([d is not None for d in cd])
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
    stats = {"windows": int(windows), "computed": int(cache.computed),
             "videos_decoded": int(cache.decoded),
             "hit_rate": round(1 - cache.computed / windows, 4) if windows else None}
    table = table.replace_schema_metadata({"flagged_videos": json.dumps(flagged, sort_keys=True),
                                           "flow_cache": json.dumps(stats, sort_keys=True)})
    return table
