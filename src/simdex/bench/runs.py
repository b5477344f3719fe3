"""Named mining configurations of the retrieval benchmarks, and running and scoring them.

Shared by :mod:`simdex.bench.retrieval`, :mod:`simdex.bench.peers` and :mod:`simdex.bench.real`,
which sit above this module (none of them imports another of the three at load time).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from simdex.bench import data as bd

LIST_K = 100
MINED_K = 10
# name, stages, recall changes, the Stage II run whose tail extends a re-ranked list
CONFIGS = (
    ("recall", ("recall",), {}, None),
    ("recall + rank", ("recall", "rank"), {}, None),
    ("recall + rank + rerank", ("recall", "rank", "rerank"), {}, "recall + rank"),
    ("pose: recall", ("recall",), {"use_language": False}, None),
    ("pose: recall + rank", ("recall", "rank"), {"use_language": False}, None),
    ("pose: recall + rank + rerank", ("recall", "rank", "rerank"), {"use_language": False},
     "pose: recall + rank"),
    ("language: recall", ("recall",), {"use_pose": False}, None),
)

@dataclass(frozen=True)
class RetrievalConfig:
    """Sizes of the benchmark (defaults: about 15 minutes on two cores)."""

    per_skill: int = 100          # synthetic pool episodes per skill (14 skills)
    frames: tuple[int, int] = (90, 150)
    robot_episodes: int = 4       # robot demonstrations per target skill
    anchor_stride: int = 10
    recall_k: int = 3000
    rerank_k: int = 30
    peer_per_skill: int = 8       # pool episodes per skill of the side-by-side with the peers
    peer_anchor_stride: int = 30
    offset: tuple[float, float, float] = (0.06, 0.03, 0.0)  # wrong wrist offset, m
    seed: int = 0
    workers: int = 2
    real: bool = True


QUICK = RetrievalConfig(per_skill=6, frames=(70, 100), robot_episodes=1, recall_k=500,
                        peer_per_skill=3, real=True)


def mine_config(name: str, cfg: RetrievalConfig, stride: int | None = None):
    """The :class:`MineConfig` of one named configuration."""
    from simdex.cascade.mine import MineConfig
    from simdex.cascade.recall import RecallConfig

    _, stages, changes, _ = next(c for c in CONFIGS if c[0] == name)
    rerank = "rerank" in stages
    return MineConfig(stages=stages, anchor_stride=stride or cfg.anchor_stride,
                      per_anchor=MINED_K if rerank else LIST_K, rerank_k=cfg.rerank_k,
                      recall=replace(RecallConfig(recall_k=cfg.recall_k), **changes))


def share_flow_cache(out: Path, cache: Path) -> None:
    """Point run directory ``out``'s ``flow_cache`` at one cache shared by a benchmark's runs
    (descriptors depend on the clip and the flow settings only)."""
    out.mkdir(parents=True, exist_ok=True)
    cache.mkdir(parents=True, exist_ok=True)
    link = out / "flow_cache"
    if not link.exists():
        link.symlink_to(cache.resolve(), target_is_directory=True)


def run_config(robot, pool, out: Path, mcfg, flow_cache: Path) -> dict:
    """Mine into ``out`` (kept if already finished with the same config), sharing one flow
    descriptor cache between runs."""
    from simdex.cascade.mine import mine
    from simdex.cascade.run import Run

    if (out / "run.json").exists():
        info = json.loads((out / "run.json").read_text())
        if info.get("config") == json.loads(json.dumps(mcfg.to_dict())):
            return info
    share_flow_cache(out, flow_cache)
    t = time.perf_counter()
    info = mine(robot, pool, out, mcfg)
    info["wall_s"] = time.perf_counter() - t
    Run.open(out)  # a finished run
    (out / "wall.json").write_text(json.dumps({"wall_s": info["wall_s"]}))
    return info


def score_runs(robot, pool, runs: Path, names, cfg: RetrievalConfig) -> dict[str, dict]:
    """precision@k, mined skill shares and time of each named configuration's run."""
    from simdex.cascade.run import Run

    pool_task = np.asarray(pool.column("task"))
    truth = bd.robot_truth(robot)
    lists, out = {}, {}
    for name in names:
        _, stages, _, tail = next(c for c in CONFIGS if c[0] == name)
        run = Run.open(runs / slug(name))
        lst = bd.stage_lists(run.candidates, stages[-1])
        mined = [(a, f, e[:MINED_K], s[:MINED_K]) for a, f, e, s in lst]
        if tail is not None:
            lst = bd.extend(lst, lists[tail])
        lists[name] = lst
        pairs = {(int(x), int(y)) for _, _, e, s in mined for x, y in zip(e, s, strict=True)}
        eps = np.array([p[0] for p in pairs], np.int64)
        wall = json.loads((runs / slug(name) / "wall.json").read_text())["wall_s"]
        out[name] = {"p": bd.precision_at(lst, pool_task, truth),
                     "shares": bd.skill_shares(eps, pool_task, bd.TARGETS),
                     "mined": len(pairs), "anchors": len(lst), "wall_s": wall,
                     "time_s": run.info["time_s"],
                     "list_len": float(np.mean([len(e) for _, _, e, _ in lst]))}
    return out


def slug(name: str) -> str:
    return name.replace(": ", "-").replace(" + ", "+").replace(" ", "_")
