"""LeRobot v2.1 and v3.0 reading, on the real G1 dataset and a v3.0 repacking of it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from simdex.errors import InputError
from simdex.sources.lerobot import LeRobotDataset, feature_array

G1 = Path(__file__).resolve().parents[1] / "data" / "g1_inspire_pick_bottle"
CAM = "observation.images.cam_high"


def copy_v21(dst: Path, episodes: list[int], src: Path = G1) -> Path:
    """A v2.1 dataset holding some real G1 episodes (data, metadata and videos)."""
    (dst / "meta").mkdir(parents=True)
    info = json.loads((src / "meta" / "info.json").read_text())
    rows = [json.loads(x) for x in (src / "meta" / "episodes.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["episode_index"] in episodes]
    info["total_episodes"] = len(rows)
    info["total_frames"] = sum(r["length"] for r in rows)
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (dst / "meta" / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    shutil.copy(src / "meta" / "tasks.jsonl", dst / "meta" / "tasks.jsonl")
    for i in episodes:
        for rel in (f"data/chunk-000/episode_{i:06d}.parquet",
                    f"videos/chunk-000/{CAM}/episode_{i:06d}.mp4"):
            if (src / rel).exists():
                (dst / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(src / rel, dst / rel)
    return dst


def write_v30(dst: Path, episodes: list[int], src: Path = G1, per_file: int = 2) -> Path:
    """Repack real G1 episodes into the v3.0 layout: several episodes per data file, one
    concatenated video per file with per-episode from/to timestamps (bytes of the v2.1 videos
    concatenated: enough for path resolution, not for decoding)."""
    info = json.loads((src / "meta" / "info.json").read_text())
    info["codebase_version"] = "v3.0"
    info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    (dst / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    pq.write_table(pa.table({"task": ["Pick up the yellow bottle on the table."],
                             "task_index": pa.array([0], pa.int64())}),
                   dst / "meta" / "tasks.parquet")
    rows, start = [], 0
    for f0 in range(0, len(episodes), per_file):
        group = episodes[f0:f0 + per_file]
        fi = f0 // per_file
        tables = [pq.read_table(src / f"data/chunk-000/episode_{i:06d}.parquet") for i in group]
        (dst / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(tables), dst / f"data/chunk-000/file-{fi:03d}.parquet")
        t_video = 0.0
        for i, t in zip(group, tables, strict=True):
            n = t.num_rows
            has_video = (src / f"videos/chunk-000/{CAM}/episode_{i:06d}.mp4").exists()
            rows.append({"episode_index": i, "tasks": ["Pick up the yellow bottle on the table."],
                         "length": n, "data/chunk_index": 0, "data/file_index": fi,
                         "dataset_from_index": start, "dataset_to_index": start + n,
                         f"videos/{CAM}/chunk_index": 0 if has_video else None,
                         f"videos/{CAM}/file_index": fi if has_video else None,
                         f"videos/{CAM}/from_timestamp": t_video if has_video else None,
                         f"videos/{CAM}/to_timestamp": t_video + n / 30 if has_video else None})
            start += n
            if has_video:
                t_video += n / 30
                vdir = dst / "videos" / CAM / "chunk-000"
                vdir.mkdir(parents=True, exist_ok=True)
                with open(vdir / f"file-{fi:03d}.mp4", "ab") as out:
                    out.write((src / f"videos/chunk-000/{CAM}/episode_{i:06d}.mp4").read_bytes())
    pq.write_table(pa.Table.from_pylist(rows), dst / "meta/episodes/chunk-000/file-000.parquet")
    return dst


def test_v21_real_g1_metadata_and_tables():
    ds = LeRobotDataset.open(G1)
    assert ds.version == "v2.1" and ds.fps == 30.0
    assert len(ds.episodes) == 100
    assert sum(e.length for e in ds.episodes) == 35965
    assert {e.task for e in ds.episodes} == {"Pick up the yellow bottle on the table."}
    with_video = [e.index for e in ds.episodes if e.videos]
    assert with_video == [1, 2, 4, 5, 7, 8, 10, 11, 12, 13]
    assert ds.video(0) == ("", 0.0, 0.0)
    rel, v0, v1 = ds.video(1)
    assert rel == f"videos/chunk-000/{CAM}/episode_000001.mp4" and v0 == 0.0
    assert v1 == pytest.approx(393 / 30)
    t = ds.episode_table(3)
    state = feature_array(t, "observation.state")
    assert state.shape == (ds.episode(3).length, 26) and state.dtype == np.float64
    assert np.array_equal(t.column("frame_index").to_numpy(), np.arange(len(state)))


def test_v30_repacked_matches_v21(tmp_path):
    eps = [0, 1, 2, 4, 9]
    v30 = LeRobotDataset.open(write_v30(tmp_path / "v30", eps))
    v21 = LeRobotDataset.open(G1)
    assert v30.version == "v3.0" and [e.index for e in v30.episodes] == eps
    assert v30.episode(2).data_file == "data/chunk-000/file-001.parquet"
    for i in eps:
        a = feature_array(v30.episode_table(i), "action")
        b = feature_array(v21.episode_table(i), "action")
        assert np.array_equal(a, b)
        assert v30.episode(i).task == v21.episode(i).task
    # Episodes 1, 2 and 4 have videos: 2 and 4 share file-001 with their own time spans.
    assert v30.video(0)[0] == ""
    rel2, f2, t2 = v30.video(2)
    rel4, f4, t4 = v30.video(4)
    assert rel2 == rel4 == f"videos/{CAM}/chunk-000/file-001.mp4"
    assert f2 == 0.0 and f4 == pytest.approx(t2) and t4 - f4 == pytest.approx(v21.episode(4)
                                                                              .length / 30)


def test_missing_files_are_clear_errors(tmp_path):
    root = copy_v21(tmp_path / "ds", [0, 1, 3])
    (root / "data/chunk-000/episode_000003.parquet").unlink()
    (root / f"videos/chunk-000/{CAM}/episode_000001.mp4").unlink()
    ds = LeRobotDataset.open(root)
    assert ds.video(1) == ("", 0.0, 0.0)  # a missing video is "no video", not an error
    assert feature_array(ds.episode_table(0), "action").shape[1] == 26
    with pytest.raises(InputError, match=r"episode 3: data file .*episode_000003.parquet"):
        ds.episode_table(3)
    with pytest.raises(InputError, match="field 'observation.stat': no such column"):
        feature_array(ds.episode_table(0), "observation.stat", "ds: episode 0")
    (root / "meta" / "tasks.jsonl").unlink()
    with pytest.raises(InputError, match="meta/tasks.jsonl is missing"):
        LeRobotDataset.open(root)
    with pytest.raises(InputError, match="meta/info.json is missing"):
        LeRobotDataset.open(tmp_path)


def test_v30_missing_episode_metadata(tmp_path):
    root = write_v30(tmp_path / "v30", [0, 1])
    (root / "meta" / "tasks.parquet").unlink()
    with pytest.raises(InputError, match="meta/tasks.parquet is missing"):
        LeRobotDataset.open(root)
    shutil.rmtree(root / "meta" / "episodes")
    with pytest.raises(InputError, match="meta/episodes"):
        LeRobotDataset.open(root)


def test_length_mismatch_is_reported(tmp_path):
    root = copy_v21(tmp_path / "ds", [0])
    p = root / "data/chunk-000/episode_000000.parquet"
    pq.write_table(pq.read_table(p).slice(0, 100), p)
    with pytest.raises(InputError, match="holds 100 frames, meta says length 479"):
        LeRobotDataset.open(root).episode_table(0)
