"""Real data end to end: Shadow-hand anchors retargeted from one real EgoDex episode (IK through
the MuJoCo model), mined against a pool of the other real episodes, find the same task."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import pytest
from conftest import EGODEX

from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.run import Run
from simdex.pool import Pool
from simdex.robot import RobotStore
from simdex.synth.robot import synth_robot


def leave_one_out(src: str, tmp: Path) -> list[str]:
    """Pool episodes' tasks ranked by their summed mined score (Σ 1/rank over anchors)."""
    held = tmp / "rest"
    for h5 in EGODEX.rglob("*.hdf5"):
        rel = h5.relative_to(EGODEX).as_posix()
        if rel != src:
            for f in (h5, h5.with_suffix(".mp4")):
                if f.exists():
                    (held / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy(f, held / f.relative_to(EGODEX))
    pool = Pool.build(held, tmp / "pool", workers=1)
    synth_robot(tmp / "ds", egodex=[str(EGODEX / src)], root=EGODEX)
    robot = RobotStore.import_dataset(tmp / "ds", tmp / "ds" / "embodiment", tmp / "robot",
                                      workers=1)
    mine(robot, pool, tmp / "run", MineConfig(stages=("recall", "rank"), anchor_stride=10))
    votes: Counter = Counter()
    for r in Run.open(tmp / "run").mined.to_pylist():
        votes[int(r["episode"])] += r["score"]
    tasks = pool.column("task")
    return [tasks[e] for e, _ in votes.most_common()]


@pytest.mark.parametrize("src, task", [
    ("add_remove_lid/1.hdf5", "Add Remove Lid"),
    ("basic_pick_and_place/2.hdf5", "basic_pick_place"),
    ("open_close/2.hdf5", "open_close_insert_remove_box"),
])
def test_same_task_episodes_come_first(src, task, tmp_path):
    ranked = leave_one_out(src, tmp_path)
    # 8 pool episodes have windows; a same-task one among the first two by chance: 0.25-0.46
    assert task in ranked[:2], ranked
    if src.startswith("add_remove_lid"):
        assert ranked[0] == task, ranked  # its only other episode comes first
