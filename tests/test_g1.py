"""The real Unitree G1 + Inspire teleoperation dataset through the built-in ``g1_inspire``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from simdex.layout import ROBOT, SHARED_DIM, WINDOW, tips_slice
from simdex.robot import Embodiment, ForwardKinematics, RobotStore

G1 = Path(__file__).resolve().parents[1] / "data" / "g1_inspire_pick_bottle"
VIDEO_EPISODES = [1, 2, 4, 5, 7, 8, 10, 11, 12, 13]


def _tips(store: RobotStore, hand: int) -> np.ndarray:
    """Wrist-local fingertips (n, 5, 3) of one hand from the stored shared action."""
    return np.asarray(store.action[:, tips_slice(hand)], np.float32).reshape(-1, 5, 3)


def test_all_episodes_frames_and_samples(g1_store):
    assert g1_store.n_episodes == 100 and g1_store.manifest["n_errors"] == 0
    assert g1_store.n_frames == 35965
    assert g1_store.n_samples == 35965 - 100 * (WINDOW - 1)
    assert set(g1_store.column("instruction")) == {"Pick up the yellow bottle on the table."}
    assert g1_store.manifest["source_root"] == str(G1)
    assert g1_store.import_stats["frames_per_s"] > 500  # FK is ~10k frames/s on one core


def test_episodes_with_and_without_video(g1_store):
    has = g1_store.column("has_video")
    idx = [int(p.split("_")[1]) for p in g1_store.column("path")]
    assert [i for i, h in zip(idx, has, strict=True) if h] == VIDEO_EPISODES
    videos = g1_store.column("video")
    for i, v in zip(idx, videos, strict=True):
        assert bool(v) == (i in VIDEO_EPISODES)
        if v:
            assert (G1 / v).is_file() and v.endswith(f"episode_{i:06d}.mp4")
    n = g1_store.column("n_samples")
    assert n[has].sum() > 0 and n[~has].sum() > 0  # both kinds give samples


def test_fingertips_within_reach(g1_store):
    for hand in (0, 1):
        d = np.linalg.norm(_tips(g1_store, hand), axis=-1)
        # open middle tip is 0.214 m from the hand base; a curled finger stays beyond 0.1 m
        assert d.max() < 0.23 and d.min() > 0.10
        # canonical x runs toward the fingers: every fingertip is in front of the wrist
        assert (_tips(g1_store, hand)[..., 0] > 0.05).all()


def test_right_hand_spread_shrinks_when_closing(g1_store):
    v = np.asarray(g1_store.robot[:, 20:24]).mean(axis=1)  # right pinky..index, 1 = open
    p = _tips(g1_store, 1)
    spread = np.linalg.norm(p - p.mean(axis=1, keepdims=True), axis=-1).mean(axis=1)
    closed, open_ = spread[v < 0.5].mean(), spread[v > 0.9].mean()
    assert (v < 0.5).sum() > 1000 and (v > 0.9).sum() > 1000
    assert closed < 0.7 * open_
    assert np.corrcoef(v, spread)[0, 1] > 0.8


def test_mask_and_robot_dims(g1_store):
    m = np.asarray(g1_store.mask)
    first = g1_store.column("first_frame")
    last = first + g1_store.column("n_frames") - 1
    inner = np.setdiff1d(np.arange(g1_store.n_frames), last)
    assert m[inner, :SHARED_DIM].all()
    assert not m[last, :12].any() and m[last, 12:SHARED_DIM].all()  # no delta after the end
    assert m[:, ROBOT][:, :26].all() and not m[:, ROBOT][:, 26:].any()
    assert not np.asarray(g1_store.robot[:, 26:]).any()
    assert (np.asarray(g1_store.valid) == 3).all()


def test_hand_mount_points_fingers_along_wrist_link():
    """At rest the fingers point along +x of the wrist yaw link, the thumb side along +z."""
    import mujoco

    fk = ForwardKinematics(Embodiment.load("g1_inspire"))
    d = mujoco.MjData(fk.model)
    mujoco.mj_kinematics(fk.model, d)
    for side, S in (("left", "L"), ("right", "R")):
        w = d.body(f"{side}_wrist_yaw_link")
        R, o = w.xmat.reshape(3, 3), w.xpos

        def local(name: str, R=R, o=o) -> np.ndarray:
            return R.T @ (d.body(name).xpos - o)

        mid = local(f"{S}_middle_tip") - local(f"{S}_hand_base_link")
        assert mid[0] > 0.2 and abs(mid[1]) < 0.02
        assert local(f"{S}_index_proximal")[2] > local(f"{S}_pinky_proximal")[2]
        assert np.allclose(local(f"{S}_hand_base_link"), [0.05, 0, 0], atol=1e-9)
    assert np.linalg.det(fk.axes[0]) == pytest.approx(-1) and np.linalg.det(fk.axes[1]) == \
        pytest.approx(1)
