"""A real simdex export for the lerobot integration tests: the bundled EgoDex episodes as the
pool, the bundled G1 dataset as anchors, mined (recall + rank) and exported with video."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# Before lerobot is imported: nothing from the hub, nothing into ~/.cache.
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("HF_LEROBOT_HOME", tempfile.mkdtemp(prefix="lerobot-home-"))
os.environ.setdefault("WANDB_MODE", "disabled")

REPO = Path(__file__).resolve().parents[1]
ROBOT_EPISODES = (0, 10, 13)  # 0 has no video (black placeholder frames); 10 and 13 do
SIZE = (64, 48)
REPO_ID = "simdex/g1"
CHUNK = 30


@pytest.fixture(scope="session")
def export(tmp_path_factory) -> Path:
    from simdex.cascade.mine import MineConfig, mine
    from simdex.export import ExportConfig, export_lerobot
    from simdex.pool import Pool
    from simdex.robot import RobotStore

    root = tmp_path_factory.mktemp("simdex")
    pool = Pool.build(REPO / "data" / "egodex_sample", root / "pool", workers=1)
    robot = RobotStore.import_dataset(REPO / "data" / "g1_inspire_pick_bottle", "g1_inspire",
                                      root / "robot", workers=1)
    mine(robot, pool, root / "run", MineConfig(anchor_stride=100, stages=("recall", "rank")))
    out = root / "export"
    export_lerobot(robot, root / "run", out,
                   config=ExportConfig(video_size=SIZE, robot_episodes=ROBOT_EPISODES))
    return out


@pytest.fixture(scope="session")
def slow_export(export) -> Path:
    """The same robot episodes and mined windows, human episodes played 2x slower."""
    from simdex.export import ExportConfig, export_lerobot

    root = export.parent
    out = root / "export-slow"
    export_lerobot(root / "robot", root / "run", out, pool=root / "pool",
                   config=ExportConfig(video_size=SIZE, robot_episodes=ROBOT_EPISODES,
                                       human_playback=2))
    return out


@pytest.fixture(scope="session")
def frames(export) -> dict:
    """The export's parquet columns as numpy arrays (n, dim), in row order."""
    import numpy as np
    import pyarrow.parquet as pq

    t = pq.read_table(export / "data/chunk-000/file-000.parquet")
    return {k: np.asarray(t.column(k).to_pylist()).reshape(t.num_rows, -1)
            for k in t.column_names}


def chunk_deltas(*keys: str, n: int = CHUNK) -> dict[str, list[float]]:
    return {k: [i / 30 for i in range(n)] for k in keys}
