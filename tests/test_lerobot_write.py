"""The LeRobot v3.0 writer: real G1 episodes (v2.1) repacked as v3.0 and read back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from simdex.errors import SimdexError
from simdex.sources.lerobot import LeRobotDataset, feature_array
from simdex.sources.lerobot_write import DEFAULT_FEATURES, write_lerobot_v30

G1 = Path(__file__).resolve().parents[1] / "data" / "g1_inspire_pick_bottle"
CAM = "observation.images.cam_high"
EPISODES = (10, 13)  # the two shortest real episodes with a video (290 and 342 frames)


@pytest.fixture(scope="module")
def g1_v30(tmp_path_factory):
    """Two real G1 episodes, read from the v2.1 release and written as v3.0 with their video."""
    src = LeRobotDataset.open(G1)
    eps, tasks, videos = [], [], []
    for i in EPISODES:
        t = src.episode_table(i)
        eps.append({k: feature_array(t, k).astype(np.float32)
                    for k in ("observation.state", "action")})
        tasks.append(src.episode(i).task)
        videos.append(G1 / src.video(i, CAM)[0])
    features = {k: src.features[k] for k in ("observation.state", "action", CAM)}
    out = tmp_path_factory.mktemp("g1v30") / "ds"
    info = write_lerobot_v30(out, eps, features, int(src.fps), tasks, videos={CAM: videos},
                             robot_type=src.info["robot_type"],
                             extra_files={"README.md": b"repacked\n"})
    return out, info, eps, tasks


def test_layout_and_info(g1_v30):
    out, info, eps, tasks = g1_v30
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == ["README.md", "data/chunk-000/file-000.parquet",
                     "meta/episodes/chunk-000/file-000.parquet", "meta/info.json",
                     "meta/stats.json", "meta/tasks.parquet",
                     f"videos/{CAM}/chunk-000/file-000.mp4"]
    on_disk = json.loads((out / "meta" / "info.json").read_text())
    assert on_disk == info
    n = sum(len(e["action"]) for e in eps)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, n, 1)
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == ("videos/{video_key}/chunk-{chunk_index:03d}/"
                                  "file-{file_index:03d}.mp4")
    assert set(info["features"]) == {"observation.state", "action", CAM, *DEFAULT_FEATURES}
    assert info["features"][CAM]["shape"] == [480, 640, 3]
    assert info["features"][CAM]["info"]["video.fps"] == 30
    assert info["features"]["observation.state"]["names"] == \
        LeRobotDataset.open(G1).features["observation.state"]["names"]


def test_data_and_episode_metadata(g1_v30):
    out, _, eps, tasks = g1_v30
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.column_names == ["observation.state", "action", *DEFAULT_FEATURES]
    assert pa.types.is_fixed_size_list(data.schema.field("action").type)
    lengths = [len(e["action"]) for e in eps]
    assert data.column("index").to_pylist() == list(range(sum(lengths)))
    ep_idx = np.repeat([0, 1], lengths)
    assert np.array_equal(data.column("episode_index").to_numpy(), ep_idx)
    frame = np.concatenate([np.arange(n) for n in lengths])
    assert np.allclose(data.column("timestamp").to_numpy(), frame / 30, atol=1e-6)

    meta = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [m["tasks"] for m in meta] == [[t] for t in tasks]
    assert [m["length"] for m in meta] == lengths
    assert [(m["dataset_from_index"], m["dataset_to_index"]) for m in meta] == \
        [(0, lengths[0]), (lengths[0], sum(lengths))]
    assert all(m["data/chunk_index"] == 0 and m["data/file_index"] == 0 for m in meta)
    v = f"videos/{CAM}/"
    assert meta[0][v + "from_timestamp"] == 0.0
    assert meta[1][v + "from_timestamp"] == pytest.approx(lengths[0] / 30)
    assert meta[1][v + "to_timestamp"] == pytest.approx(sum(lengths) / 30)
    s = np.asarray(meta[1]["stats/action/mean"])
    assert np.allclose(s, eps[1]["action"].mean(0), atol=1e-5)
    assert meta[1]["stats/action/count"] == [lengths[1]]
    assert np.asarray(meta[0][f"stats/{CAM}/mean"]).shape == (3, 1, 1)

    tasks_t = pq.read_table(out / "meta/tasks.parquet")
    pandas_meta = json.loads(tasks_t.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]  # pd.read_parquet restores the index
    assert tasks_t.to_pylist() == [{"task_index": 0, "task": tasks[0]}]


def test_stats_json_matches_the_frames(g1_v30):
    out, _, eps, _ = g1_v30
    stats = json.loads((out / "meta" / "stats.json").read_text())
    allx = np.concatenate([e["observation.state"] for e in eps]).astype(np.float64)
    st = stats["observation.state"]
    assert np.allclose(st["mean"], allx.mean(0), atol=1e-5)
    assert np.allclose(st["std"], allx.std(0), atol=1e-5)
    assert np.allclose(st["min"], allx.min(0)) and np.allclose(st["max"], allx.max(0))
    assert st["count"] == [len(allx)]
    assert {"q01", "q10", "q50", "q90", "q99"} <= set(st)
    assert set(stats) == {"observation.state", "action", CAM, *DEFAULT_FEATURES}


def test_read_back_through_the_reader(g1_v30):
    import cv2

    out, _, eps, tasks = g1_v30
    ds = LeRobotDataset.open(out)
    assert ds.version == "v3.0" and [e.task for e in ds.episodes] == tasks
    for i, ep in enumerate(eps):
        t = ds.episode_table(i)
        for k in ("observation.state", "action"):
            assert np.array_equal(feature_array(t, k).astype(np.float32), ep[k])
    rel, t0, t1 = ds.video(1, CAM)
    assert (t0, t1) == pytest.approx((len(eps[0]["action"]) / 30,
                                      (len(eps[0]["action"]) + len(eps[1]["action"])) / 30))
    cap = cv2.VideoCapture(str(out / rel))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == sum(len(e["action"]) for e in eps)
    cap.release()


def _tiny(n: int = 4) -> dict:
    return {"observation.state": np.zeros((n, 2), np.float32)}


FT = {"observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]}}


@pytest.mark.parametrize("episodes, tasks, features, message", [
    ([_tiny()], ["t", "u"], FT, "2 tasks for 1 episodes"),
    ([{"observation.state": np.full((3, 2), np.nan, np.float32)}], ["t"], FT, "NaN"),
    ([{"other": np.zeros((3, 2))}], ["t"], FT, "missing feature"),
    ([_tiny()], ["t"], {"observation.state": {"dtype": "float32", "shape": [3]}}, "shape"),
    ([_tiny()], ["t"], {"a/b": {"dtype": "float32", "shape": [2]}}, "'/'"),
    ([_tiny()], ["t"], {**FT, "index": {"dtype": "int64", "shape": [1]}}, "writer itself"),
])
def test_bad_inputs_are_refused(tmp_path, episodes, tasks, features, message):
    with pytest.raises(SimdexError, match=message):
        write_lerobot_v30(tmp_path / "ds", episodes, features, 30, tasks)
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_existing_dataset_needs_overwrite(tmp_path):
    write_lerobot_v30(tmp_path / "ds", [_tiny(3)], FT, 30, ["t"])
    with pytest.raises(SimdexError, match="already exists"):
        write_lerobot_v30(tmp_path / "ds", [_tiny(5)], FT, 30, ["t"])
    write_lerobot_v30(tmp_path / "ds", [_tiny(5)], FT, 30, ["t"], overwrite=True)
    assert LeRobotDataset.open(tmp_path / "ds").episodes[0].length == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
