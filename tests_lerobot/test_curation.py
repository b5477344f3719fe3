"""A curated run, exported, loads in LeRobot with exactly the curated mined samples."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest


@pytest.fixture(scope="module")
def curated(export, tmp_path_factory):
    """The conftest's run with its most-mined pool episode rejected, exported without video."""
    from simdex.cascade.run import Run
    from simdex.curation import Rejection, curate
    from simdex.export import ExportConfig, export_lerobot

    root = export.parent
    run = tmp_path_factory.mktemp("curated") / "run"
    shutil.copytree(root / "run", run)
    eps = Run.open(run).mined.column("episode").to_numpy()
    vals, counts = np.unique(eps, return_counts=True)
    ep = int(vals[np.argmax(counts)])
    summary = curate(run, [Rejection(episode=ep, reason="lerobot test")])
    out = run.parent / "export"
    export_lerobot(root / "robot", run, out, pool=root / "pool",
                   config=ExportConfig(video=False, robot_episodes=(0,)))
    return run, out, ep, summary


def pairs(table) -> set[tuple[int, int]]:
    return set(zip(table.column("episode").to_pylist(), table.column("start_frame").to_pylist(),
                   strict=True))


def test_the_export_holds_the_mined_samples_less_the_rejected_refilled(export, curated):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from simdex.cascade.run import Run

    run, out, ep, summary = curated
    before = Run.open(export.parent / "run").mined
    after = Run.open(run).mined
    ds = LeRobotDataset("simdex/g1-curated", root=out)
    cols = ("source", "source_episode", "source_frame", "sample_start")
    t = pq.read_table(out / "data", columns=[*cols, "index"]).to_pydict()
    assert len(ds) == len(t["source"])
    starts = {(e, f) for s, e, f, st in zip(*(t[c] for c in cols), strict=True) if s == 1 and st}
    rejected = {p for p in pairs(before) if p[0] == ep}
    assert rejected and starts == pairs(after)
    assert starts == (pairs(before) - rejected) | (pairs(after) - pairs(before))
    assert len(pairs(before) - pairs(after)) == summary["rejected_samples"]
    # a human row reads through LeRobot's dataset class, robot dims masked
    human = next(i for s, i in zip(t["source"], t["index"], strict=True) if s == 1)
    item = ds[int(human)]
    assert int(item["source"]) == 1 and not item["mask.action"][42:].any()
