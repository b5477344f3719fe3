"""Pool store on the real EgoDex episodes: contents, determinism, resume, bad input."""

from __future__ import annotations

import filecmp
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import EGODEX, copy_episodes

from simdex.errors import SimdexError, StoreError
from simdex.layout import WINDOW
from simdex.pool import Pool

STORE_FILES = ["manifest.json", "episodes.parquet", "errors.parquet", "instructions.parquet",
               "embeddings.npy", "frames/action.npy", "frames/valid.npy", "frames/wrist.npy",
               "samples/episode.npy", "samples/start.npy", "samples/valid.npy"]


def same_store(a: Path, b: Path) -> bool:
    return all(filecmp.cmp(a / f, b / f, shallow=False) for f in STORE_FILES)


def test_real_pool_contents(real_pool):
    s = real_pool.summary()
    assert s["episodes"] == 13
    frames = real_pool.column("n_frames")
    assert s["frames"] == frames.sum() == 1698
    # one sample per start frame with a full 31-frame window; short episodes give none
    assert s["samples"] == int(np.maximum(frames - (WINDOW - 1), 0).sum())
    assert s["short_episodes"] == 4  # 20, 22, 27 and 29 frames
    ep = real_pool.episodes.to_pylist()
    by_path = {e["path"]: e for e in ep}
    assert by_path["add_remove_lid/0.hdf5"]["task"] == "Add Remove Lid"
    assert by_path["basic_pick_and_place/0.hdf5"]["has_video"]
    assert not by_path["basic_pick_and_place/1.hdf5"]["has_video"]
    # no confidences group: flagged as unknown, not treated as zero
    assert not by_path["vertical_pick_place/49.hdf5"]["confidence_known"]
    assert by_path["vertical_pick_place/49.hdf5"]["valid_left"] == 1.0
    # a hand with zero confidence all along is invalid although its transforms look fine
    assert by_path["sort_beads/9.hdf5"]["valid_left"] == 0.0
    assert by_path["sort_beads/9.hdf5"]["valid_right"] > 0.9
    assert real_pool.embeddings.shape == (len(real_pool.instructions), 384)
    np.testing.assert_allclose(np.linalg.norm(real_pool.embeddings, axis=1), 1.0, atol=1e-5)


def test_fingertips_are_hand_sized_and_mirrored(real_pool):
    from simdex.layout import finger_slice

    a = np.asarray(real_pool.action, dtype=np.float32)
    ok = np.asarray(real_pool.valid)
    for h, bit in ((0, 1), (1, 2)):
        mid = a[(ok & bit) > 0][:, finger_slice(h, 2)]
        dist = np.linalg.norm(mid, axis=1)
        assert 0.08 < np.median(dist) < 0.2        # middle fingertip 8-20 cm from the wrist
        assert np.median(mid[:, 0]) > 0.07          # canonical +x points to the fingers
        assert np.median(mid[:, 1]) > 0.0           # and they curl toward +y, both hands


def test_windows_gather(real_pool):
    ids = np.array([0, 5, real_pool.n_samples - 1])
    w = real_pool.windows(ids)
    assert w.shape == (3, WINDOW, 42)
    start = real_pool.sample_start[ids[1]]
    np.testing.assert_array_equal(w[1], real_pool.action[start:start + WINDOW].astype(np.float32))
    ep, fr = real_pool.sample_episode[ids], real_pool.sample_frame(ids)
    np.testing.assert_array_equal(real_pool.sample_id(ep, fr), ids)


def test_same_bytes_for_any_worker_count(tmp_path):
    a = Pool.build(EGODEX, tmp_path / "w1", workers=1, shard_episodes=5)
    b = Pool.build(EGODEX, tmp_path / "w2", workers=2, shard_episodes=5)
    assert a.n_samples == b.n_samples > 0
    assert same_store(a.path, b.path)
    assert not (a.path / "_shards").exists()


def test_killed_build_resumes_to_the_same_store(tmp_path):
    ref = Pool.build(EGODEX, tmp_path / "ref", workers=1, shard_episodes=2)
    out = tmp_path / "killed"
    code = ("import sys; from simdex.pool import Pool; "
            f"Pool.build({str(EGODEX)!r}, {str(out)!r}, workers=1, shard_episodes=2)")
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    staging = tmp_path / ".killed.partial"  # shards are built beside the output
    while time.time() < deadline and len(list(staging.glob("_shards/*/_DONE"))) < 2:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert not (out / "manifest.json").exists()
    assert len(list(staging.glob("_shards/*/_DONE"))) >= 2
    resumed = Pool.build(EGODEX, out, workers=1, shard_episodes=2)
    assert same_store(ref.path, resumed.path)


def _corrupt(root: Path) -> dict[str, str]:
    """Damage copies of real episodes in five ways; returns path -> expected reason fragment."""
    good = ["basic_pick_and_place/0", "open_close/1", "add_remove_lid/0", "vertical_pick_place/49",
            "stock_unstock_fridge/14", "charge_uncharge_airpods/45", "lock_unlock_key/9"]
    copy_episodes(root, [g + ".hdf5" for g in good])
    bad = {}
    p = root / "open_close/1.hdf5"
    with h5py.File(p, "r+") as f:
        t = f["transforms/rightHand"][()]
        t[40:53, 0, 3] = np.nan
        f["transforms/rightHand"][...] = t
    bad["open_close/1.hdf5"] = "13 frame(s) with non-finite"  # those frames invalid, file kept
    with h5py.File(root / "add_remove_lid/0.hdf5", "r+") as f:
        del f["transforms/leftIndexFingerTip"]
    bad["add_remove_lid/0.hdf5"] = "missing joint"
    with h5py.File(root / "vertical_pick_place/49.hdf5", "r+") as f:
        t = f["transforms/leftHand"][()]
        t[3, :3, :3] *= 2.0
        f["transforms/leftHand"][...] = t
    bad["vertical_pick_place/49.hdf5"] = "not a rotation"
    with h5py.File(root / "stock_unstock_fridge/14.hdf5", "r+") as f:
        f.attrs["llm_description"] = ""
    bad["stock_unstock_fridge/14.hdf5"] = "empty instruction"
    data = (root / "charge_uncharge_airpods/45.hdf5").read_bytes()
    (root / "charge_uncharge_airpods/45.hdf5").write_bytes(data[: len(data) // 3])
    bad["charge_uncharge_airpods/45.hdf5"] = "unreadable"
    # an mp4 with the wrong number of frames: keep the episode, drop the video, say so
    shutil.copy(EGODEX / "lock_unlock_key/9.mp4", root / "basic_pick_and_place/0.mp4")
    bad["basic_pick_and_place/0.mp4"] = "video has"
    return bad


def test_bad_inputs_are_reported_and_skipped(tmp_path):
    bad = _corrupt(tmp_path / "root")
    pool = Pool.build(tmp_path / "root", tmp_path / "pool", workers=1)
    errors = dict(zip(pool.errors.column("path").to_pylist(),
                      pool.errors.column("reason").to_pylist(), strict=True))
    assert set(errors) == set(bad)
    for path, fragment in bad.items():
        assert fragment in errors[path], (path, errors[path])
    paths = pool.column("path").tolist()
    assert paths == ["basic_pick_and_place/0.hdf5", "lock_unlock_key/9.hdf5", "open_close/1.hdf5"]
    first = int(pool.column("first_frame")[2])
    right = (np.asarray(pool.valid[first:first + 60]) & 2) > 0
    assert not right[40:53].any() and right[:40].any()  # exactly the NaN frames lost the hand
    assert not pool.column("has_video")[0]
    assert pq.read_table(pool.path / "errors.parquet").column_names == ["path", "reason"]
    assert len(pool.summary()["errors"]) == len(bad)


def test_empty_root_and_missing_store_are_clear_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SimdexError, match="no EgoDex episodes"):
        Pool.build(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(StoreError, match="no such store directory"):
        Pool.open(tmp_path / "nothing")
    (tmp_path / "nothing").mkdir()
    with pytest.raises(StoreError, match="not a simdex store"):
        Pool.open(tmp_path / "nothing")


def test_cli_build_and_info(tmp_path):
    root = copy_episodes(tmp_path / "root", ["basic_pick_and_place/1.hdf5", "open_close/3.hdf5"])
    run = [sys.executable, "-m", "simdex"]
    r = subprocess.run(run + ["pool", "build", str(root), "--out", str(tmp_path / "p"),
                              "--workers", "1"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(run + ["pool", "info", str(tmp_path / "p")], capture_output=True, text=True)
    assert r.returncode == 0 and "samples" in r.stdout and "basic_pick_place" in r.stdout
    r = subprocess.run(run + ["pool", "info", str(tmp_path / "nope")], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "no such store directory" in r.stderr
