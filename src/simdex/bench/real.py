"""Retrieval on the bundled real EgoDex episodes, leave one out.

Every real episode long enough for a window is retargeted onto the Shadow hand
(``synth_robot`` from EgoDex, with head-camera clips) and imported as a robot store. For each
episode whose task has another real episode, a pool is built from all the *other* real
episodes, the cascade mines it with every anchor of the robot store, and the anchors of the
left-out episode are scored: is the first candidate from an episode of the same task? Chance
is the share of the pool's episodes that have that task.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from simdex.bench import data as bd

NAMES = ("pose: recall + rank", "recall + rank", "recall + rank + rerank")
ALIGNED = ("pose: recall + rank", "recall + rank")
"""Configurations also run on the robot store aligned to each leave-one-out pool."""


def _loo_pool(work: Path, files: list[Path], leave: Path, workers: int):
    from simdex.pool import Pool

    root = work / f"pool_root_{leave.parent.name}_{leave.stem}"
    shutil.rmtree(root, ignore_errors=True)
    for f in files:
        if f == leave:
            continue
        (root / f.parent.name).mkdir(parents=True, exist_ok=True)
        for g in (f, f.with_suffix(".mp4")):
            if g.exists():
                (root / f.parent.name / g.name).symlink_to(g.resolve())
    return Pool.build(root, work / f"pool_{leave.parent.name}_{leave.stem}", workers=workers)


def _aligned_copy(robot, pool, out: Path):
    """A copy of the robot store aligned to ``pool`` (kept when already fitted to it)."""
    from simdex.robot import RobotStore
    from simdex.robot.align import align
    from simdex.store import store_checksum

    if (out / "manifest.json").exists():
        copy = RobotStore.open(out)
        if copy.alignment is not None and copy.alignment.pool.get("sha256") == store_checksum(
                pool):
            return copy
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(robot.path, out)
    copy = RobotStore.open(out)
    align(copy, pool)
    return RobotStore.open(out)


def loo_inputs(work: Path):
    """The leave-one-out's inputs: the robot store (every real episode retargeted onto the
    Shadow hand), the real episode files, each robot episode's source path, its task label,
    and the task counts."""
    work.mkdir(parents=True, exist_ok=True)
    files = sorted(bd.REAL.rglob("*.hdf5"))
    robot = bd.robot_store(work, "robot", (), 0, 0, egodex=files, root=bd.REAL)
    prov = json.loads((Path(robot.manifest["source_root"]) / "simdex_synth.json").read_text())
    src = {int(e["episode_index"]): e["path"] for e in prov["episodes"]}
    ep_path = [src[int(json.loads(m)["episode_index"])] for m in robot.column("metadata")]
    truth = bd.robot_truth(robot)
    return robot, files, ep_path, truth, Counter(truth.tolist())


def loo_pools(work: Path, files: list[Path], ep_path: list[str], truth: np.ndarray,
              counts: Counter, workers: int):
    """Each left-out episode whose task has another episode to find, with the pool of the
    others: yields ``(episode, its path, pool, the pool's task per episode, run key)``."""
    for e, rel in enumerate(ep_path):
        if counts[truth[e]] < 2:
            continue  # no other episode of this task to find
        pool = _loo_pool(work, files, bd.REAL / rel, workers)
        yield e, rel, pool, np.asarray(pool.column("task")), \
            f"{Path(rel).parent.name}_{Path(rel).stem}"


def top1_hits(run_dir: Path, stage: str, e: int, pool_task: np.ndarray,
              truth: np.ndarray) -> list[float]:
    """Per anchor of robot episode ``e``: 1.0 where the first candidate of ``stage`` is from a
    pool episode of its true task, else 0.0 (anchors with an empty list left out)."""
    from simdex.cascade.run import Run

    lists = [x for x in bd.stage_lists(Run.open(run_dir).candidates, stage) if x[0] == e]
    return [float(pool_task[ep[0]] == truth[e]) for _, _, ep, _ in lists if len(ep)]


def real_table(work: Path, cfg) -> dict:
    """Top-1 same-task rate per configuration over the left-out episodes' anchors."""
    from simdex.bench.runs import mine_config, run_config, slug

    robot, files, ep_path, truth, counts = loo_inputs(work)
    names = NAMES + tuple(f"{n}, aligned" for n in ALIGNED)
    hits = {n: [] for n in names}
    chance, rows = [], []
    for e, rel, pool, pool_task, key in loo_pools(work, files, ep_path, truth, counts,
                                                  cfg.workers):
        chance.append(float(np.mean(pool_task[pool.column("n_samples") > 0] == truth[e])))
        row = {"episode": rel, "task": truth[e]}
        aligned = _aligned_copy(robot, pool, work / "robot_aligned" / key)
        for name in names:
            base = name.removesuffix(", aligned")
            mcfg = mine_config(base, cfg)
            mcfg = replace(mcfg, recall=replace(mcfg.recall, recall_k=min(cfg.recall_k,
                                                                          pool.n_samples)))
            out = work / "runs" / key / slug(name)
            run_config(aligned if name != base else robot, pool, out, mcfg, work / "flow_cache")
            h = top1_hits(out, mcfg.stages[-1], e, pool_task, truth)
            hits[name] += h
            row[name] = float(np.mean(h)) if h else float("nan")
        rows.append(row)
    return {"episodes": rows, "chance": float(np.mean(chance)) if chance else float("nan"),
            "top1": {n: float(np.mean(v)) if v else float("nan") for n, v in hits.items()},
            "anchors": len(hits[NAMES[0]]), "robot_episodes": robot.n_episodes}
