"""LeRobot's dataset class and dataset tools on a simdex export: loading with video and 30-step
chunks, split / merge / delete_episodes (Python API and ``lerobot-edit-dataset``) and
``lerobot-dataset-viz`` (a saved .rrd recording)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import CHUNK, REPO_ID, SIZE, chunk_deltas

from simdex.layout import SHARED_DIM

COLUMNS = ("action", "mask.action", "observation.state", "mask.state", "source",
           "source_episode", "source_frame", "sample_start", "mask.camera")
VIDEO = "observation.images.head"
BIN = Path(sys.executable).parent


def _rows(root: Path) -> dict[str, np.ndarray]:
    """Every data file of a dataset, rows in ``index`` order."""
    tables = [pq.read_table(f) for f in sorted((root / "data").rglob("*.parquet"))]
    cols = {k: np.concatenate([np.asarray(t.column(k).to_pylist()).reshape(t.num_rows, -1)
                               for t in tables]) for k in (*COLUMNS, "index", "episode_index")}
    order = np.argsort(cols["index"][:, 0], kind="stable")
    return {k: v[order] for k, v in cols.items()}


def _tasks(root: Path) -> list[str]:
    """Each row's task string (LeRobot renumbers task_index when it splits or merges)."""
    t = pq.read_table(root / "meta/tasks.parquet").to_pandas()
    name = dict(zip(t["task_index"], t.index, strict=True))
    tables = [pq.read_table(f, columns=["index", "task_index"])
              for f in sorted((root / "data").rglob("*.parquet"))]
    index = np.concatenate([t.column("index").to_numpy() for t in tables])
    task = np.concatenate([t.column("task_index").to_numpy() for t in tables])
    return [name[i] for i in task[np.argsort(index, kind="stable")]]


def _episode_bounds(frames: dict) -> list[tuple[int, int]]:
    ep = frames["episode_index"][:, 0]
    cut = np.flatnonzero(np.diff(ep)) + 1
    starts, ends = np.r_[0, cut], np.r_[cut, len(ep)]
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def _dataset(root: Path, backend: str = "pyav", repo_id: str = REPO_ID, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, video_backend=backend, **kw)


@pytest.mark.parametrize("backend", ["pyav", "torchcodec"])
def test_loads_with_video_and_30_step_chunks(export, frames, backend):
    ds = _dataset(export, backend, delta_timestamps=chunk_deltas("action", "mask.action"))
    info = json.loads((export / "meta/info.json").read_text())
    assert len(ds) == info["total_frames"] == len(frames["index"])
    assert ds.num_episodes == info["total_episodes"] == len(_episode_bounds(frames))
    assert ds.meta.camera_keys == [VIDEO]  # the masks are not mistaken for cameras
    bounds = _episode_bounds(frames)
    src, cam = frames["source"][:, 0], frames["mask.camera"][:, 0].astype(bool)
    robot_video = next(a for a, b in bounds if src[a] == 0 and cam[a])
    human = next(a for a, b in bounds if src[a] == 1)
    placeholder = next(a for a, b in bounds if not cam[a])
    for i in (robot_video, human):
        item = ds[i]
        assert item["action"].shape == (CHUNK, 88) and item["mask.action"].shape == (CHUNK, 88)
        assert not item["action_is_pad"].any()  # a mined window is 31 frames: a full chunk
        assert np.array_equal(item["action"].numpy(), frames["action"][i:i + CHUNK])
        assert np.array_equal(item["mask.action"].numpy(),
                              frames["mask.action"][i:i + CHUNK].astype(bool))
        img = item[VIDEO]
        assert tuple(img.shape) == (3, SIZE[1], SIZE[0]) and 0 <= img.min() <= img.max() <= 1
        assert img.mean() > 0.05  # a real frame
    assert not ds[human]["mask.action"][:, SHARED_DIM:].any()  # human rows: robot dims masked
    assert ds[robot_video]["mask.action"][:, SHARED_DIM:].any()
    assert ds[placeholder][VIDEO].max() < 0.05  # black, and mask.camera says so
    assert not ds[placeholder]["mask.camera"]
    last = bounds[0][1] - 1  # an episode's last frame: the rest of the chunk is padding
    assert int(ds[last]["action_is_pad"].sum()) == CHUNK - 1
    # each video frame is its own frame: consecutive frames of a real episode differ
    a, b = ds[robot_video + 5][VIDEO], ds[robot_video + 25][VIDEO]
    assert (a - b).abs().mean() > 1e-3


def test_human_episodes_at_the_robots_pace_load_as_chunks(export, slow_export, frames):
    import torch

    from simdex.pool import Pool
    from simdex.train.data import ChunkSource

    ds = _dataset(slow_export, delta_timestamps=chunk_deltas("action", "mask.action"),
                  repo_id="simdex/g1-slow")
    slow = _rows(slow_export)
    assert json.loads((slow_export / "meta/simdex.json").read_text())[
        "human_playback"]["rate"] == 2.0
    human = np.flatnonzero((slow["source"][:, 0] == 1) & (slow["sample_start"][:, 0] > 0))
    assert len(human) == int(((frames["source"] == 1) & (frames["sample_start"] > 0)).sum())
    pool = Pool.open(export.parent / "pool")
    sid = pool.sample_id(slow["source_episode"][human, 0], slow["source_frame"][human, 0])
    want = ChunkSource(pool, sid, playback=2).gather(np.arange(len(sid)))
    for j, i in enumerate(human[:8]):  # a LeRobot chunk at a mined start: simdex train's
        item = ds[int(i)]
        assert not item["action_is_pad"].any()
        assert torch.allclose(item["action"], torch.from_numpy(want.actions[j]), atol=1e-6)
        assert np.array_equal(item["mask.action"].numpy(), want.mask[j])
        assert tuple(item[VIDEO].shape) == (3, SIZE[1], SIZE[0])


def test_split_merge_delete_episodes(export, frames, tmp_path):
    from lerobot.datasets import dataset_tools as dt

    ds = _dataset(export)
    n_eps, bounds = ds.meta.total_episodes, _episode_bounds(frames)
    k = 7
    parts = dt.split_dataset(ds, {"a": list(range(k)), "b": list(range(k, n_eps))},
                             output_dir=tmp_path / "split")
    assert parts["a"].meta.total_episodes == k and parts["b"].meta.total_episodes == n_eps - k
    assert parts["a"].meta.total_frames == bounds[k - 1][1]
    merged = dt.merge_datasets([parts["a"], parts["b"]], f"{REPO_ID}_merged",
                               output_dir=tmp_path / "merged")
    got = _rows(tmp_path / "merged")
    for c in COLUMNS:  # split then merge gives back every row
        assert np.array_equal(got[c], frames[c]), c
    assert _tasks(tmp_path / "merged") == _tasks(export)
    # LeRobot rebuilds stats.json from the episodes' stats: still the export's valid-only ones
    want = json.loads((export / "meta/stats.json").read_text())
    for key in ("action", "observation.state", VIDEO):
        for s in ("mean", "std", "min", "max"):
            assert np.allclose(np.asarray(merged.meta.stats[key][s]), np.asarray(want[key][s]),
                               rtol=1e-5, atol=1e-6), (key, s)
    img = merged[bounds[1][0] + 3][VIDEO]  # re-encoded video (AV1) still decodes the frame
    ref = ds[bounds[1][0] + 3][VIDEO]
    assert (img - ref).abs().mean() < 0.05

    drop = [0, n_eps - 1]
    kept = dt.delete_episodes(ds, drop, output_dir=tmp_path / "deleted",
                              repo_id=f"{REPO_ID}_deleted")
    assert kept.meta.total_episodes == n_eps - 2
    rows = np.concatenate([np.arange(a, b) for e, (a, b) in enumerate(bounds) if e not in drop])
    got = _rows(tmp_path / "deleted")
    assert kept.meta.total_frames == len(rows)
    for c in COLUMNS:
        assert np.array_equal(got[c], frames[c][rows]), c
    assert _tasks(tmp_path / "deleted") == [_tasks(export)[i] for i in rows]
    # the robot dims' statistics of what is left stay near the valid values, not near the
    # placeholder zeros of the human rows (which would give std ~0.1 on dims of std ~1e-3)
    m = got["mask.action"].astype(bool)
    std = np.asarray(kept.meta.stats["action"]["std"])
    checked = 0
    for d in range(SHARED_DIM, 88):
        valid = got["action"][m[:, d], d]
        if not len(valid):  # a dim the G1 never fills: mean 0, std 1 throughout
            continue
        checked += 1
        assert std[d] <= 2 * max(valid.std(), want["action"]["std"][d]) + 1e-6, d
    assert checked > 20 and (got["source"][:, 0] == 1).any()


def _cli(args: list[str], home: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_LEROBOT_HOME": str(home), "HF_HUB_OFFLINE": "1"}
    res = subprocess.run([str(BIN / args[0]), *args[1:]], env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def test_edit_dataset_cli(export, frames, tmp_path):
    """``lerobot-edit-dataset`` on the export in LeRobot's cache layout (HF_LEROBOT_HOME/repo)."""
    import shutil

    home = tmp_path / "home"
    shutil.copytree(export, home / REPO_ID)
    n = len(_episode_bounds(frames))
    cut = n // 2  # the mined subset is capped (5 % of the pool): a few human episodes only
    assert n >= 4
    _cli(["lerobot-edit-dataset", "--repo_id", REPO_ID, "--operation.type", "split",
          "--operation.splits", json.dumps({"train": list(range(cut)),
                                            "val": list(range(cut, n))})], home)
    _cli(["lerobot-edit-dataset", "--repo_id", f"{REPO_ID}_merged", "--operation.type", "merge",
          "--operation.repo_ids", f"['{REPO_ID}_train', '{REPO_ID}_val']"], home)
    _cli(["lerobot-edit-dataset", "--repo_id", REPO_ID, "--new_repo_id", f"{REPO_ID}_del",
          "--operation.type", "delete_episodes", "--operation.episode_indices", "[1, 3]"], home)
    info = {s: json.loads((home / f"{REPO_ID}_{s}" / "meta/info.json").read_text())
            for s in ("train", "val", "merged", "del")}
    assert info["train"]["total_episodes"] == cut and info["val"]["total_episodes"] == n - cut
    assert info["merged"]["total_frames"] == len(frames["index"])
    assert info["del"]["total_episodes"] == n - 2
    got = _rows(home / f"{REPO_ID}_merged")
    for c in COLUMNS:
        assert np.array_equal(got[c], frames[c]), c


def test_dataset_viz_saves_a_recording(export, frames, tmp_path):
    import rerun.dataframe as rdf
    from lerobot.scripts.lerobot_dataset_viz import visualize_dataset

    from simdex.export import VIDEO_KEY

    bounds = _episode_bounds(frames)
    e = 1
    ds = _dataset(export, episodes=[e])
    path = visualize_dataset(ds, episode_index=e, batch_size=16, num_workers=0, mode="local",
                             save=True, output_dir=tmp_path / "api")
    rec = rdf.load_recording(path)
    entities = {c.entity_path for c in rec.schema().component_columns()}
    assert {f"/{VIDEO_KEY}", "/action/0", "/action/87", "/state/0"} <= entities
    n = rec.view(index="frame_index", contents="/action/0").select().read_all().num_rows
    assert n == bounds[e][1] - bounds[e][0]  # every frame of the episode logged
    # the command itself (torchcodec, its default decoder), writing a .rrd instead of a viewer
    home = tmp_path / "home"
    _cli(["lerobot-dataset-viz", "--repo-id", REPO_ID, "--root", str(export), "--episode-index",
          "3", "--save", "1", "--output-dir", str(tmp_path / "cli"), "--num-workers", "0"], home)
    rrd = list((tmp_path / "cli").glob("*.rrd"))
    assert len(rrd) == 1 and rrd[0].stat().st_size > 10_000
