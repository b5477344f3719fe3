"""Synthetic EgoDex episodes: real layout, real conventions, determinism, distinct skills, pool."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from simdex.cli import main
from simdex.layout import WINDOW, delta_slice, tips_slice
from simdex.sources.egodex import instruction_of, process_episode, read_raw
from simdex.store import Store
from simdex.synth import SKILLS, SynthConfig, generate_episode, synth_pool, write_egodex

REAL = Path(__file__).resolve().parents[1] / "data" / "egodex_sample"
REAL_FILE = REAL / "add_remove_lid" / "0.hdf5"  # has every attribute, which_llm_description too


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> tuple[Path, list[Path]]:
    cfg = SynthConfig(seed=7, episodes=4, skills=("twist", "pour"), frames=(60, 80), video=True)
    out = tmp_path_factory.mktemp("synth")
    return out, write_egodex(out, cfg)


def _attr_kind(f: h5py.File, name: str) -> tuple:
    """HDF5 type of an attribute: class, vlen string and charset, rank."""
    aid = f.attrs.get_id(name)
    t = aid.get_type()
    if t.get_class() == h5py.h5t.STRING:
        return ("string", t.is_variable_str(), t.get_cset(), len(aid.shape))
    return (t.get_class(), t.get_size(), len(aid.shape))


def test_layout_matches_a_real_file(synth):
    _, files = synth
    with h5py.File(REAL_FILE) as real, h5py.File(files[0]) as f:
        assert sorted(f.attrs) == sorted(real.attrs)
        for k in f.attrs:
            assert _attr_kind(f, k) == _attr_kind(real, k), k
        assert set(f) == {"transforms", "confidences", "camera"}
        n = f["transforms/hip"].shape[0]
        assert set(f["transforms"]) <= set(real["transforms"])
        assert set(f["confidences"]) == set(f["transforms"]) - {"camera"}
        for group, tail in (("transforms", (4, 4)), ("confidences", ())):
            for name, d in f[group].items():
                r = real[group][name]
                assert (d.dtype, d.shape, d.chunks, d.compression) == \
                       (r.dtype, (n,) + tail, r.chunks, r.compression), name
        np.testing.assert_array_equal(f["camera/intrinsic"][()], real["camera/intrinsic"][()])
        for side in ("left", "right"):
            for j in ("Hand", "ThumbTip", "IndexFingerTip", "MiddleFingerTip", "RingFingerTip",
                      "LittleFingerTip", "IndexFingerKnuckle", "MiddleFingerKnuckle",
                      "LittleFingerKnuckle", "ThumbKnuckle"):
                assert f"{side}{j}" in f["transforms"]


def test_reads_back_through_the_egodex_reader(synth):
    root, files = synth
    for path in files:
        raw = read_raw(path, root)
        rec = process_episode(raw)
        assert rec.task == path.parent.name and rec.n_frames == raw.n_frames
        assert rec.video == str(path.with_suffix(".mp4").relative_to(root))
        assert rec.instruction == instruction_of(raw.attrs) and rec.instruction != "None"
        which = raw.attrs["which_llm_description"]
        assert which in ("1", "2") and raw.attrs["llm_type"] == "reversible" or which == "1"
        assert isinstance(raw.attrs["annotated"], bool)
        assert all(isinstance(x, str) for x in raw.attrs["llm_verbs"])
        assert np.isfinite(rec.action).all() and rec.action.shape == (rec.n_frames, 42)


def test_conventions_match_the_real_files():
    cfg = SynthConfig(seed=11, dropout=0.0, lost_hand=0.0)
    for k, skill in enumerate(SKILLS):
        raw = generate_episode(np.random.default_rng(k), skill, cfg)
        T = {j: v.astype(np.float64) for j, v in raw.transforms.items()}
        assert (T["hip"][:, 1, 1] > 0.9).all()                       # hip +Y close to world up
        hip_inv = np.linalg.inv(T["hip"])
        left = (hip_inv @ T["leftHand"])[:, :3, 3].mean(0)
        right = (hip_inv @ T["rightHand"])[:, :3, 3].mean(0)
        assert left[0] > 0 > right[0] and left[2] > 0.2 and right[2] > 0.2  # +X left, +Z ahead
        for side, sign in (("left", 1.0), ("right", -1.0)):
            w_inv = np.linalg.inv(T[f"{side}Hand"])
            mk = (w_inv @ T[f"{side}MiddleFingerKnuckle"])[:, :3, 3]
            ref = sign * np.array([0.087, -0.002, -0.008])
            cos = mk @ ref / np.linalg.norm(mk, axis=1) / np.linalg.norm(ref)
            assert cos.min() > 0.999 and 0.075 < np.linalg.norm(mk, axis=1).mean() < 0.1
            tip = (w_inv @ T[f"{side}MiddleFingerTip"])[:, :3, 3]
            assert (sign * tip[:, 0] > 0.04).all()                    # fingers along ±X
            assert 0.08 < np.linalg.norm(tip, axis=1).mean() < 0.2
            # OpenCV camera: the hands are in front of it and inside the 1920x1080 image
            cam = np.einsum("nij,nj->ni", np.linalg.inv(T["camera"])[:, :3, :3],
                            T[f"{side}Hand"][:, :3, 3]) + np.linalg.inv(T["camera"])[:, :3, 3]
            uv = (cam @ raw.intrinsic.T.astype(np.float64))[:, :2] / cam[:, 2:]
            inside = (cam[:, 2] > 0) & (uv >= 0).all(1) & (uv[:, 0] < 1920) & (uv[:, 1] < 1080)
            assert inside.mean() > 0.9, (skill, side)
        c = raw.confidences
        assert (c["hip"] == 1.0).all() and "camera" not in c
        assert 0.85 < np.median(c["rightHand"]) <= 1.0
        assert 0.2 < np.median(c["leftIndexFingerTip"]) < 0.85


def test_dropouts_lower_confidence_and_invalidate_frames():
    cfg = SynthConfig(seed=0, dropout=1.0, lost_hand=0.0)
    raw = generate_episode(np.random.default_rng(3), "wipe", cfg, n_frames=120)
    rec = process_episode(raw)
    for h, side in enumerate(("left", "right")):
        low = raw.confidences[f"{side}Hand"] < 0.2
        assert 6 <= low.sum() <= 45
        assert not (rec.valid[low] & (1 << h)).any()


def test_same_seed_same_bytes(tmp_path):
    cfg = SynthConfig(seed=3, episodes=2, skills=("flick", "insert"), frames=(40, 50), video=True)
    a, b = write_egodex(tmp_path / "a", cfg), write_egodex(tmp_path / "b", cfg)
    c = write_egodex(tmp_path / "c", SynthConfig(seed=4, episodes=2, skills=cfg.skills,
                                                 frames=cfg.frames))

    def digest(p: Path) -> str:
        return hashlib.sha256(p.read_bytes()).hexdigest()

    for x, y, z in zip(a, b, c, strict=True):
        assert digest(x) == digest(y) and digest(x.with_suffix(".mp4")) == digest(
            y.with_suffix(".mp4"))
        assert digest(x) != digest(z)


def test_video_has_exactly_n_frames(synth):
    _, files = synth
    cap = cv2.VideoCapture(str(files[0].with_suffix(".mp4")))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    with h5py.File(files[0]) as f:
        n = f["transforms/hip"].shape[0]
    assert len(frames) == n and frames[0].shape == (180, 320, 3)
    # the skeletons move: consecutive frames differ, and something besides background is drawn
    assert np.mean([np.abs(frames[i + 1].astype(int) - frames[i]).sum() > 0
                    for i in range(n - 1)]) > 0.9
    assert (frames[n // 2] > 150).any()


def _windows(per_skill: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cfg = SynthConfig(seed=5, frames=(100, 130))
    X, y, ep = [], [], []
    for s, skill in enumerate(SKILLS):
        for e in range(per_skill):
            rec = process_episode(generate_episode(np.random.default_rng([5, s, e]), skill, cfg))
            for t in range(0, rec.n_frames - WINDOW, 10):
                if ((rec.valid[t:t + WINDOW] & 3) == 3).all():
                    X.append(rec.action[t:t + WINDOW - 1])
                    y.append(s)
                    ep.append(s * 100 + e)
    return np.array(X), np.array(y), np.array(ep)


def test_skills_are_distinct_by_motion_and_consistent_across_episodes():
    X, y, ep = _windows(per_skill=4)
    swapped = X.copy()  # a left-handed operator leads with the left hand: compare swapped too
    for a, b in ((delta_slice(0), delta_slice(1)), (tips_slice(0), tips_slice(1))):
        swapped[..., a], swapped[..., b] = X[..., b], X[..., a]
    scale = np.ones(42)
    scale[:12] = 30.0  # deltas per frame -> per second, comparable with fingertip metres
    D, S = (X * scale).reshape(len(X), -1), (swapped * scale).reshape(len(X), -1)
    mu, sd = D.mean(0), D.std(0) + 1e-6
    D, S = (D - mu) / sd, (S - mu) / sd
    dist = np.minimum(((D[:, None] - D[None]) ** 2).sum(-1), ((D[:, None] - S[None]) ** 2).sum(-1))
    dist[ep[:, None] == ep[None]] = np.inf  # neighbours from other episodes only
    accuracy = (y[dist.argmin(1)] == y).mean()
    assert accuracy > 0.6, accuracy  # chance is 1/14
    finite = np.isfinite(dist)
    same = dist[(y[:, None] == y[None]) & finite].mean()
    assert same < 0.8 * dist[y[:, None] != y[None]].mean()


def test_synth_pool_exact_count_worker_independent_and_resumable(tmp_path):
    cfg = SynthConfig(seed=1, frames=(60, 120))
    one = synth_pool(tmp_path / "w1", 2500, cfg, workers=1, shard_samples=1000)
    assert Store.open(tmp_path / "w1").n_samples == 2500 and one.n_episodes > 3
    synth_pool(tmp_path / "w2", 2500, cfg, workers=2, shard_samples=1000)

    class Killed(Exception):
        pass

    def die(done: int, total: int) -> None:
        if done == 1:
            raise Killed

    with pytest.raises(Killed):  # killed after the first shard
        synth_pool(tmp_path / "resumed", 2500, cfg, workers=1, shard_samples=1000, progress=die)
    assert not (tmp_path / "resumed" / "manifest.json").exists()
    synth_pool(tmp_path / "resumed", 2500, cfg, workers=1, shard_samples=1000)
    files = sorted(p.relative_to(tmp_path / "w1") for p in (tmp_path / "w1").rglob("*")
                   if p.is_file())
    assert Path("frames/action.npy") in files and Path("episodes.parquet") in files
    for other in ("w2", "resumed"):
        for f in files:
            assert (tmp_path / "w1" / f).read_bytes() == (tmp_path / other / f).read_bytes(), f
    stamp = (tmp_path / "w1" / "manifest.json").stat().st_mtime_ns
    assert synth_pool(tmp_path / "w1", 2500, cfg, workers=1, shard_samples=1000).n_samples == 2500
    assert (tmp_path / "w1" / "manifest.json").stat().st_mtime_ns == stamp  # nothing rebuilt
    tasks = set(Store.open(tmp_path / "w1").column("task"))
    assert tasks <= set(SKILLS) and len(tasks) > 3


def test_cli_writes_episodes(tmp_path, capsys):
    rc = main(["synth", "egodex", "--out", str(tmp_path), "--episodes", "3",
               "--skills", "push", "flick", "--frames", "35", "40"])
    assert rc == 0
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.hdf5")) == [
        "flick/0.hdf5", "push/0.hdf5", "push/1.hdf5"]
    assert main(["synth", "egodex", "--out", str(tmp_path), "--skills", "juggle"]) == 2
    assert "unknown skill" in capsys.readouterr().err
