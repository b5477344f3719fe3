"""LeRobot v3.0 export of the real G1 robot store and windows mined from the real EgoDex pool."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from simdex.cascade.mine import MineConfig, mine, sample_random
from simdex.cli import main
from simdex.errors import SimdexError
from simdex.export import VIDEO_KEY, ExportConfig, export_lerobot, human_segments
from simdex.io import sha256_file
from simdex.layout import ROBOT, SHARED_DIM, WINDOW, delta_slice, tips_slice
from simdex.sources.lerobot import LeRobotDataset, feature_array
from simdex.store import LEFT, RIGHT, write_sealed
from simdex.train.data import MOTION_DIMS, ChunkSource

ROBOT_EPISODES = (0, 10, 13)  # 0 has no video; 10 and 13 are the shortest with one
SIZE = (64, 48)  # small frames keep the encode and the writer's video statistics quick
G1 = Path(__file__).resolve().parents[1] / "data" / "g1_inspire_pick_bottle"
STATS = ("min", "max", "mean", "std", "count")


@pytest.fixture(scope="module")
def g1_run(g1_store, real_pool, tmp_path_factory):
    out = tmp_path_factory.mktemp("export_run") / "run"
    mine(g1_store, real_pool, out, MineConfig(anchor_stride=100, stages=("recall", "rank")))
    return out


@pytest.fixture(scope="module")
def exported(g1_store, g1_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "ds"
    res = export_lerobot(g1_store, g1_run, out,
                         config=ExportConfig(video_size=SIZE, robot_episodes=ROBOT_EPISODES))
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    cols = {k: _array(data, k) for k in data.column_names}
    return res, out, cols


def _array(table: pa.Table, name: str) -> np.ndarray:
    """A column as (n, dim); bool columns too (simdex's feature_array takes numbers only)."""
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
    return col.to_numpy(zero_copy_only=False).reshape(len(col), 1)


def _episodes(out: Path) -> pa.Table:
    return pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")


def _rows(cols: dict, source: int) -> np.ndarray:
    return np.flatnonzero(cols["source"][:, 0] == source)


def test_layout_follows_lerobot_rules(exported):
    """The rules LeRobot's v3.0 reader relies on (utils.py, lerobot_dataset.py)."""
    res, out, cols = exported
    info = json.loads((out / "meta/info.json").read_text())
    ft = info["features"]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    n_eps = len(ROBOT_EPISODES) + res.n_human_episodes  # a human episode per mined segment
    assert res.n_human_episodes >= 2
    assert info["robot_type"] == "g1_inspire" and info["splits"] == {"train": f"0:{n_eps}"}
    assert ft["action"] == {"dtype": "float32", "shape": [88], "names": ft["action"]["names"]}
    assert len(ft["action"]["names"]) == 88 and ft["mask.action"]["dtype"] == "bool"
    assert ft[VIDEO_KEY]["shape"] == [SIZE[1], SIZE[0], 3]
    assert ft[VIDEO_KEY]["names"] == ["height", "width", "channels"]
    assert all("/" not in k and {"dtype", "shape", "names"} <= set(f) for k, f in ft.items())
    # get_hf_features_from_features: shape (1,) -> Value(dtype), (k,) -> Sequence(length=k).
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert sorted(data.column_names) == sorted(k for k, f in ft.items() if f["dtype"] != "video")
    for k in data.column_names:
        typ, f = data.schema.field(k).type, ft[k]
        if f["shape"] == [1]:
            assert typ == pa.from_numpy_dtype(np.dtype(f["dtype"])), k
        else:
            assert pa.types.is_fixed_size_list(typ) and typ.list_size == f["shape"][0], k
    # dataset_to_policy_features: only the real inputs and the action carry its prefixes.
    assert sorted(k for k in ft if k.startswith(("observation", "action"))) == \
        ["action", "observation.images.head", "observation.state"]

    n = info["total_frames"]
    assert n == res.n_frames == len(cols["index"]) and np.array_equal(cols["index"][:, 0],
                                                                      np.arange(n))
    eps = _episodes(out).to_pylist()
    assert info["total_episodes"] == len(eps) == n_eps
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("task").to_pylist(),
                       strict=True))
    assert info["total_tasks"] == len(task_of)
    for e in eps:
        a, b = e["dataset_from_index"], e["dataset_to_index"]
        assert b - a == e["length"] and e["data/chunk_index"] == e["data/file_index"] == 0
        assert np.all(cols["episode_index"][a:b, 0] == e["episode_index"])
        assert np.array_equal(cols["frame_index"][a:b, 0], np.arange(b - a))
        assert np.allclose(cols["timestamp"][a:b, 0], np.arange(b - a) / 30, atol=1e-5)
        assert {task_of[int(t)] for t in cols["task_index"][a:b, 0]} == set(e["tasks"])
        assert e[f"videos/{VIDEO_KEY}/from_timestamp"] == pytest.approx(a / 30)
        assert e[f"videos/{VIDEO_KEY}/to_timestamp"] == pytest.approx(b / 30)
        assert e["stats/action/count"] == [e["length"]]
        assert all(f"stats/{k}/{s}" in e for k in ft for s in STATS)
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(ft)
    # a video counts its sampled frames (as LeRobot's), the placeholders' nowhere
    seen = {int(e) for e in cols["episode_index"][cols["mask.camera"][:, 0] > 0, 0]}
    camera = sum(e[f"stats/{VIDEO_KEY}/count"][0] for e in eps if e["episode_index"] in seen)
    assert 0 < camera <= int((cols["mask.camera"][:, 0] > 0).sum())
    for k, s in stats.items():
        want = [camera] if k == VIDEO_KEY else [n]
        assert {*STATS, "q01", "q50", "q99"} <= set(s) and s["count"] == want, k
    # over valid entries only: a masked dim's zeros never count
    m = cols["mask.action"].astype(bool)
    a = cols["action"].astype(np.float64)
    for d in (0, 20, 50, 87):
        want = a[m[:, d], d]
        if len(want):
            assert stats["action"]["mean"][d] == pytest.approx(want.mean(), abs=1e-5)
            assert stats["action"]["std"][d] == pytest.approx(want.std(), abs=1e-5)
        else:
            assert stats["action"]["mean"][d] == 0 and stats["action"]["std"][d] == 1
    assert m[:, 50].any() and not m[:, 50].all()  # human rows mask the robot dims
    sm = cols["mask.state"].astype(bool)
    st = cols["observation.state"].astype(np.float64)
    assert stats["observation.state"]["mean"][20] == pytest.approx(st[sm[:, 20], 20].mean(),
                                                                  abs=1e-5)
    # the video's statistics leave the black placeholder episodes out
    vid = stats[VIDEO_KEY]["mean"]
    assert min(np.ravel(vid)) > 0.05
    # lerobot's conventions: no extra key looks like an output or a camera
    extra = [k for k in ft if k not in ("action", "observation.state", VIDEO_KEY)]
    assert not [k for k in extra if k.startswith(("action", "observation")) or "image" in k]


def _lerobot_aggregate(parts: list[dict]) -> dict:
    """LeRobot's ``aggregate_feature_stats`` (compute_stats.py, 0.4): what split, merge and
    delete_episodes write as the new stats.json, from the episodes' stats and counts."""
    mean = np.stack([np.asarray(p["mean"], np.float64) for p in parts])
    var = np.stack([np.asarray(p["std"], np.float64) ** 2 for p in parts])
    n = np.stack([np.asarray(p["count"], np.float64) for p in parts])
    total = n.sum(0)
    while n.ndim < mean.ndim:
        n = n[..., None]
    m = (mean * n).sum(0) / total
    v = ((var + (mean - m) ** 2) * n).sum(0) / total
    return {"mean": m, "std": np.sqrt(v),
            "min": np.min([np.asarray(p["min"]) for p in parts], 0),
            "max": np.max([np.asarray(p["max"]) for p in parts], 0)}


def test_lerobot_merging_episode_stats_gives_back_valid_only_stats(exported):
    """After lerobot-edit-dataset (split / merge / delete_episodes) LeRobot rebuilds stats.json
    from the episodes' stats weighted by count: that must stay valid-only, not fall back toward
    the placeholder zeros of masked dims and black frames."""
    res, out, cols = exported
    stats = json.loads((out / "meta/stats.json").read_text())
    eps = _episodes(out).to_pylist()
    for key in ("action", "observation.state", VIDEO_KEY):
        parts = [{s: e[f"stats/{key}/{s}"] for s in STATS} for e in eps]
        got = _lerobot_aggregate(parts)
        for s in ("mean", "std", "min", "max"):
            assert np.allclose(got[s], np.asarray(stats[key][s]), rtol=1e-6, atol=1e-7), (key, s)
    # a subset (what split and delete_episodes keep): human episodes only. Their robot dims are
    # masked everywhere, so those dims keep the dataset's valid-only statistics, not 0 and 1
    human = sorted({int(e) for e in cols["episode_index"][_rows(cols, 1), 0]})
    got = _lerobot_aggregate([{s: eps[i][f"stats/action/{s}"] for s in STATS} for i in human])
    want = np.asarray(stats["action"]["std"])[ROBOT]
    assert np.allclose(got["std"][ROBOT], want) and np.ptp(want) > 0
    assert np.allclose(got["mean"][ROBOT], np.asarray(stats["action"]["mean"])[ROBOT])


def test_robot_episodes_equal_the_store_frames(exported, g1_store):
    res, out, cols = exported
    assert res.n_robot_episodes == len(ROBOT_EPISODES)
    rows = _rows(cols, 0)
    ep, frame = cols["source_episode"][rows, 0], cols["source_frame"][rows, 0]
    assert list(dict.fromkeys(ep.astype(int))) == list(ROBOT_EPISODES)
    g = (g1_store.column("first_frame")[ep.astype(int)] + frame).astype(np.int64)
    assert len(g) == sum(int(g1_store.column("n_frames")[e]) for e in ROBOT_EPISODES)
    mask = np.asarray(g1_store.mask[g])
    want = np.concatenate([g1_store.action[g].astype(np.float32), g1_store.robot[g]], axis=1)
    assert np.array_equal(cols["mask.action"][rows].astype(bool), mask)
    assert np.array_equal(cols["action"][rows], np.where(mask, want, 0.0).astype(np.float32))
    assert mask[:, ROBOT].any() and mask[:, :SHARED_DIM].any()
    # observation.state is exactly ChunkSource.gather's state at every sample start, but for
    # the wrist deltas: the trainer's state holds the last motion there, the export none.
    starts = rows[cols["sample_start"][rows, 0] > 0]
    assert len(starts) == sum(int(g1_store.column("n_samples")[e]) for e in ROBOT_EPISODES)
    sid = g1_store.sample_id(cols["source_episode"][starts, 0].astype(int),
                             cols["source_frame"][starts, 0].astype(int))
    batch = ChunkSource(g1_store).gather(sid)
    pose = ~MOTION_DIMS
    assert np.array_equal(cols["observation.state"][starts][:, pose], batch.state[:, pose])
    assert np.array_equal(cols["mask.state"][starts].astype(bool)[:, pose],
                          batch.state_mask[:, pose])
    assert not cols["observation.state"][starts][:, MOTION_DIMS].any()
    assert not cols["mask.state"][:, delta_slice(0)].any()
    assert not cols["mask.state"][:, delta_slice(1)].any()


def _check_human_masks(cols: dict, pool) -> int:
    """Human rows: robot dims masked, hands masked by the pool's validity bits; returns the
    number of rows with an invalid hand."""
    rows = _rows(cols, 1)
    g = (pool.column("first_frame")[cols["source_episode"][rows, 0].astype(int)]
         + cols["source_frame"][rows, 0]).astype(np.int64)
    mask = cols["mask.action"][rows].astype(bool)
    assert not mask[:, ROBOT].any() and not cols["action"][rows][:, ROBOT].any()
    valid = np.asarray(pool.valid[g])
    for h, bit in enumerate((LEFT, RIGHT)):
        ok = (valid & bit) > 0
        for sl in (delta_slice(h), tips_slice(h)):
            assert np.array_equal(mask[:, sl], np.repeat(ok[:, None], sl.stop - sl.start, 1))
    a = np.asarray(pool.action[g], dtype=np.float32)
    assert np.array_equal(cols["action"][rows][:, :SHARED_DIM],
                          np.where(mask[:, :SHARED_DIM], a, 0))
    assert np.array_equal(cols["mask.state"][rows].astype(bool)[:, :SHARED_DIM],
                          mask[:, :SHARED_DIM] & ~_delta_dims())
    return int(((valid & (LEFT | RIGHT)) != (LEFT | RIGHT)).sum())


def _delta_dims() -> np.ndarray:
    d = np.zeros(SHARED_DIM, dtype=bool)
    d[delta_slice(0)] = d[delta_slice(1)] = True
    return d


def test_human_rows_are_the_mined_windows_masked(exported, g1_run, real_pool):
    res, out, cols = exported
    rows = _rows(cols, 1)
    ep = cols["source_episode"][rows, 0].astype(int)
    fr = cols["source_frame"][rows, 0].astype(int)
    pairs = set(zip(ep.tolist(), fr.tolist(), strict=True))
    assert len(pairs) == len(rows)  # merged windows: no frame is stored twice
    mined = pq.read_table(g1_run / "mined.parquet")
    want = set(zip(mined.column("episode").to_pylist(), mined.column("start_frame").to_pylist(),
                   strict=True))
    starts = cols["sample_start"][rows, 0] > 0
    assert set(zip(ep[starts].tolist(), fr[starts].tolist(), strict=True)) == want
    assert res.n_human_windows == len(want) and res.n_human_episodes < len(want)
    assert all((e, f + k) in pairs for e, f in want for k in range(WINDOW))
    assert len(pairs) == len({(e, f + k) for e, f in want for k in range(WINDOW)})

    _check_human_masks(cols, real_pool)
    sid = real_pool.sample_id(ep[starts], fr[starts])
    pose = ~MOTION_DIMS
    assert np.array_equal(cols["observation.state"][rows[starts]][:, pose],
                          ChunkSource(real_pool, sid).gather(np.arange(len(sid))).state[:, pose])
    tasks = {t for e in _episodes(out).to_pylist() for t in e["tasks"]}
    assert set(real_pool.column("instruction")[np.unique(ep)]) <= tasks


def test_random_windows_with_one_hand_mask_the_other(g1_store, real_pool, tmp_path):
    sample_random(real_pool, 600, 0, tmp_path / "random")
    out = tmp_path / "ds"
    export_lerobot(g1_store, tmp_path / "random", out,
                   config=ExportConfig(video=False, robot_episodes=(10,)))
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    cols = {k: _array(data, k) for k in data.column_names}
    assert _check_human_masks(cols, real_pool) > 0


def test_video_frames_match_the_episodes(exported, real_pool):
    import cv2

    res, out, cols = exported
    path = out / f"videos/{VIDEO_KEY}/chunk-000/file-000.mp4"
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr)
    cap.release()
    frames = np.stack(frames)
    assert frames.shape == (res.n_frames, SIZE[1], SIZE[0], 3)
    valid = cols["mask.camera"][:, 0] > 0
    src, ep = cols["source"][:, 0], cols["source_episode"][:, 0].astype(int)
    human_video = real_pool.column("has_video")[ep[src == 1]]
    assert np.array_equal(valid[src == 1], human_video) and human_video.any()
    assert not valid[(src == 0) & (ep == 0)].any() and valid[(src == 0) & (ep == 10)].all()
    assert res.n_with_video == len(set(cols["episode_index"][valid, 0].tolist())) > 2
    mean = frames.reshape(len(frames), -1).mean(1)
    assert mean[~valid].max() < 3 and mean[valid].min() > 10  # black placeholders, real frames
    # EgoDex 16:9 letterboxed into 4:3: black bars above and below; G1 4:3 fills the frame.
    bar = frames[:, :4].reshape(len(frames), -1).mean(1)
    assert bar[(src == 1) & valid].max() < 3 and bar[(src == 0) & valid].min() > 10


def test_reads_back_through_simdex_reader(exported):
    res, out, cols = exported
    ds = LeRobotDataset.open(out)
    assert ds.version == "v3.0" and ds.video_keys == [VIDEO_KEY]
    assert len(ds.episodes) == len(ROBOT_EPISODES) + res.n_human_episodes
    for e in ds.episodes:
        t = ds.episode_table(e.index)
        a = feature_array(t, "action")
        ix = feature_array(t, "index")[:, 0].astype(int)
        assert np.array_equal(a, cols["action"][ix]) and len(a) == e.length
        rel, t0, t1 = ds.video(e.index)
        assert rel and t1 - t0 == pytest.approx(e.length / 30)
    meta = json.loads((out / "meta/simdex.json").read_text())
    assert meta["source_codes"] == {"robot": 0, "human": 1}
    assert meta["counts"]["human_windows"] == res.n_human_windows
    assert len(meta["norm_stats"]["mean"]) == 88
    assert meta["norm_stats"]["count"][50] > 0 and meta["norm_stats"]["count"][87] == 0


def test_same_inputs_give_the_same_bytes(exported, g1_store, g1_run, tmp_path):
    _, out, _ = exported
    again = tmp_path / "again"
    export_lerobot(g1_store, g1_run, again,
                   config=ExportConfig(video_size=SIZE, robot_episodes=ROBOT_EPISODES))
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (out / f).read_bytes() == (again / f).read_bytes(), f


def test_human_windows_merge_where_they_overlap_or_touch(real_pool):
    e = int(np.argmax(real_pool.column("n_samples")))
    starts = [0, 10, 41, 72, 104, 104]  # 10 overlaps 0; 41 touches 10's end; 104 leaves a gap
    segs = human_segments(real_pool, real_pool.sample_id(np.full(6, e), np.array(starts)))
    assert [(s.episode, s.start, s.length, s.starts) for s in segs] == \
        [(e, 0, 72 + WINDOW, (0, 10, 41, 72)), (e, 104, WINDOW, (0,))]


def _human_episodes(cols: dict) -> list[np.ndarray]:
    """Each human episode's rows, in frame order."""
    rows = _rows(cols, 1)
    ep = cols["episode_index"][rows, 0]
    return [rows[ep == e][np.argsort(cols["frame_index"][rows[ep == e], 0])]
            for e in np.unique(ep)]


def test_human_episodes_played_at_the_robots_pace(exported, g1_store, g1_run, real_pool,
                                                  tmp_path):
    res1, _, cols1 = exported  # rate 1: the store has no alignment, so auto is 1
    out = tmp_path / "slow"
    res = export_lerobot(g1_store, g1_run, out, config=ExportConfig(
        video_size=SIZE, robot_episodes=ROBOT_EPISODES, human_playback=2))
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    cols = {k: _array(data, k) for k in data.column_names}
    meta = json.loads((out / "meta/simdex.json").read_text())
    assert meta["human_playback"]["rate"] == 2.0
    assert json.loads((exported[1] / "meta/simdex.json").read_text())[
        "human_playback"]["rate"] == 1.0
    # robot episodes untouched; each human episode twice as many rows, less one
    assert np.array_equal(cols["action"][_rows(cols, 0)], cols1["action"][_rows(cols1, 0)])
    eps, eps1 = _human_episodes(cols), _human_episodes(cols1)
    assert [len(e) for e in eps] == [2 * len(e) - 1 for e in eps1]
    assert res.n_human_windows == res1.n_human_windows
    assert res.n_frames - res1.n_frames == sum(len(e) - 1 for e in eps1)
    for rows, rows1 in zip(eps, eps1, strict=True):
        # every other row is a recorded frame, with its wrist deltas halved
        same = rows[::2]
        assert np.array_equal(cols["source_frame"][same], cols1["source_frame"][rows1])
        assert np.array_equal(cols["source_frame"][rows[1::2]], cols1["source_frame"][rows1[:-1]])
        a, a1 = cols["action"][same], cols1["action"][rows1]
        assert np.allclose(a[:, ~MOTION_DIMS], a1[:, ~MOTION_DIMS])
        assert np.allclose(a[:, MOTION_DIMS], a1[:, MOTION_DIMS] / 2)
        assert np.array_equal(cols["sample_start"][same], cols1["sample_start"][rows1])
        assert not cols["sample_start"][rows[1::2]].any()
    # a mined start's 30 rows are the chunk simdex train reads at the same rate
    rows = np.concatenate(eps)
    starts = rows[cols["sample_start"][rows, 0] > 0]
    sid = real_pool.sample_id(cols["source_episode"][starts, 0], cols["source_frame"][starts, 0])
    want = ChunkSource(real_pool, sid, playback=2).gather(np.arange(len(sid)))
    where = {int(r): i for i, r in enumerate(rows)}
    chunk = np.array([[rows[where[int(r)] + k] for k in range(30)] for r in starts])
    assert np.allclose(cols["action"][chunk], want.actions, atol=1e-6)
    assert np.array_equal(cols["mask.action"][chunk] > 0, want.mask)
    # the video repeats each human frame (two rows per frame, the last once)
    ds = LeRobotDataset.open(out)
    human = [e for e in ds.episodes if feature_array(ds.episode_table(e.index), "source")[0, 0]]
    assert sorted(e.length for e in human) == sorted(len(e) for e in eps)
    # a rate that is not whole: starts at the nearest row, the same windows
    res = export_lerobot(g1_store, g1_run, tmp_path / "slow25", config=ExportConfig(
        video=False, robot_episodes=(10,), human_playback=2.5))
    data = pq.read_table(tmp_path / "slow25/data/chunk-000/file-000.parquet")
    c25 = {k: _array(data, k) for k in data.column_names}
    assert [len(e) for e in _human_episodes(c25)] == [
        int(np.floor((len(e) - 1) * 2.5)) + 1 for e in eps1]
    assert res.n_human_windows == res1.n_human_windows
    assert np.isfinite(c25["action"]).all()
    with pytest.raises(SimdexError, match="human_playback"):
        ExportConfig(human_playback=0.5)


def test_no_video_and_a_broken_video_still_give_valid_datasets(g1_store, g1_run, tmp_path):
    res = export_lerobot(g1_store, g1_run, tmp_path / "novideo",
                         config=ExportConfig(video=False, robot_episodes=(10,)))
    info = json.loads((tmp_path / "novideo/meta/info.json").read_text())
    assert info["video_path"] is None and VIDEO_KEY not in info["features"]
    assert "mask.camera" not in info["features"] and not (tmp_path / "novideo/videos").exists()
    assert res.n_with_video == 0 and LeRobotDataset.open(tmp_path / "novideo").video_keys == []

    # A copy of the store whose episode 10 names a missing video and 13 an undecodable one
    # (the container opens, the AV1 data is zeroed): both are exported with placeholders.
    broken = tmp_path / "robot"
    shutil.copytree(g1_store.path, broken)
    t = pq.read_table(broken / "episodes.parquet")
    video = t.column("video").to_pylist()
    raw = bytearray((G1 / video[13]).read_bytes())
    raw[len(raw) // 20:len(raw) * 19 // 20] = bytes(len(raw) * 19 // 20 - len(raw) // 20)
    (tmp_path / "zeroed.mp4").write_bytes(raw)
    video[10], video[13] = "videos/missing.mp4", str(tmp_path / "zeroed.mp4")
    t = t.set_column(t.column_names.index("video"), "video", pa.array(video, pa.string()))
    pq.write_table(t, broken / "episodes.parquet")
    # the edit is deliberate: record it in the manifest, or the store refuses to open as tampered
    man = json.loads((broken / "manifest.json").read_text())
    man["files"]["episodes.parquet"] = {"bytes": (broken / "episodes.parquet").stat().st_size,
                                        "sha256": sha256_file(broken / "episodes.parquet")}
    write_sealed(broken / "manifest.json", man)
    res = export_lerobot(broken, None, tmp_path / "broken",
                         config=ExportConfig(video_size=SIZE, robot_episodes=(10, 13, 12)))
    ds = LeRobotDataset.open(tmp_path / "broken")
    assert res.n_with_video == 1 and res.n_human_episodes == 0 and len(ds.episodes) == 3
    valid = [_array(ds.episode_table(i), "mask.camera") for i in range(3)]
    assert not valid[0].any() and not valid[1].any() and valid[2].all()


def test_bad_use_is_refused(g1_store, g1_run, real_pool, tmp_path):
    with pytest.raises(SimdexError, match="no robot episode 100"):
        export_lerobot(g1_store, None, tmp_path / "a", config=ExportConfig(robot_episodes=(100,)))
    with pytest.raises(SimdexError, match="not a robot store"):
        export_lerobot(real_pool, None, tmp_path / "b")
    with pytest.raises(SimdexError, match="even"):
        ExportConfig(video_size=(65, 48))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_cli(g1_store, g1_run, real_pool, tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["export", "lerobot", "--robot", str(g1_store.path), "--human", str(g1_run),
            "--pool", str(real_pool.path), "--out", str(out), "--no-video",
            "--robot-episodes", "10,13"]
    assert main(args) == 0
    assert "2 robot + " in capsys.readouterr().out
    assert [e.length for e in LeRobotDataset.open(out).episodes[:2]] == [290, 342]
    assert main(args) == 2 and "already exists" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0
    assert main(args + ["--overwrite", "--human-playback", "3"]) == 0
    meta = json.loads((out / "meta/simdex.json").read_text())
    assert meta["human_playback"]["rate"] == 3.0 and meta["config"]["human_playback"] == 3.0
    with pytest.raises(SystemExit):
        main(args + ["--overwrite", "--human-playback", "0.5"])
    assert "the rate must be a number >= 1" in capsys.readouterr().err


def test_robot_dims_keep_the_joint_names(exported):
    """info.json names the robot dims by the dataset's joints (its own info.json names), the
    unused padding robot.NN; the shared dims keep their names."""
    _, out, _ = exported
    ft = json.loads((out / "meta/info.json").read_text())["features"]
    src = json.loads((G1 / "meta/info.json").read_text())["features"]
    joints = src["action"]["names"][0]
    for key in ("action", "mask.action", "observation.state", "mask.state"):
        names = ft[key]["names"]
        assert names[SHARED_DIM:SHARED_DIM + 26] == joints, key
        assert names[SHARED_DIM + 26] == "robot.26" and names[0] == "d_left.trans_x"
        assert len(set(names)) == 88
    meta = json.loads((out / "meta/simdex.json").read_text())
    assert meta["action_names"][SHARED_DIM] == "kLeftShoulderPitch"
