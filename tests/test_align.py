"""Embodiment alignment, time scales and hands with fewer fingers (issue 15).

The "robot" of most tests is the real EgoDex pool itself, moved by a known wrong wrist site,
rotation, scale or speed (``simdex.bench.robustness.corrupt_store``): the truth is then exact.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import subprocess
import sys

import numpy as np
import pytest

from simdex.bench.robustness import Corruption, corrupt_store
from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.ranking import best_time_scale, fused_ranks, motion_features
from simdex.cascade.recall import RecallConfig, pose_descriptors
from simdex.cascade.run import Run
from simdex.errors import SimdexError
from simdex.layout import finger_slice, tips_slice
from simdex.robot import RobotStore
from simdex.robot.align import (
    AlignSettings,
    align,
    fit_alignment,
    suggested_time_scales,
)

OFFSET = (0.03, -0.02, 0.01)


@pytest.fixture(scope="module")
def human_robot(real_pool, tmp_path_factory):
    """The real pool as a robot store, clean and with a 3.7 cm wrong wrist site, turned by
    12° and 1.25x the size."""
    root = tmp_path_factory.mktemp("align")
    rot = tuple(float(v) for v in np.array([0.0, 0.6, 0.8]) * math.radians(12))
    clean = corrupt_store(real_pool, root / "clean", Corruption("clean", "clean", 0))
    bad = corrupt_store(real_pool, root / "bad", Corruption(
        "bad", "mixed", 1, offset=OFFSET, rotation=rot, scale=1.25))
    return clean, bad, rot


def _fast() -> AlignSettings:
    return AlignSettings(pool_samples=20_000, robot_frames=1_500)


def test_fit_recovers_the_injected_transform(human_robot, real_pool):
    _, bad, rot = human_robot
    a = fit_alignment(bad, real_pool, _fast())
    assert set(a.hands) == {"left", "right"}
    for h in a.hands.values():
        # truth: the human wrist is −Qeᵀe from the named site, Q = Qeᵀ, s = 1/1.25
        from simdex.representation import rotvec_to_matrix

        Qe = rotvec_to_matrix(np.asarray(rot))
        assert np.linalg.norm(np.asarray(h.offset) + Qe.T @ np.asarray(OFFSET)) < 0.005
        assert abs(h.scale * 1.25 - 1) < 0.03
        assert abs(h.rotation_deg - 12) < 1.5
        assert h.converged and not h.at_rotation_limit
        assert h.residual_after < 0.5 * h.residual_before


def test_aligned_view_undoes_the_corruption(human_robot, real_pool):
    clean, bad, _ = human_robot
    a = fit_alignment(bad, real_pool, _fast())
    view = copy.copy(bad)
    view.action, view.wrist = a.apply(bad.action, bad.wrist, bad.mask)
    ok = np.asarray(bad.mask[:, :42])
    got, want = np.asarray(view.action, np.float32), np.asarray(clean.action, np.float32)
    tips = np.zeros(42, bool)
    tips[tips_slice(0)] = tips[tips_slice(1)] = True
    # fingertips back within a few mm, wrist deltas within a fraction of a mm per frame
    assert np.abs(got - want)[:, tips][ok[:, tips]].max() < 0.01
    assert np.percentile(np.abs(got - want)[:, :12][ok[:, :12]], 99) < 5e-4
    assert np.abs(got - want)[:, tips][ok[:, tips]].mean() < 0.003
    assert np.all(got[~ok] == 0)  # masked entries stay zero


def test_alignment_is_stored_reported_and_replaced(human_robot, real_pool, tmp_path, caplog):
    import shutil

    _, bad, _ = human_robot
    path = tmp_path / "robot"
    shutil.copytree(bad.path, path)
    store = RobotStore.open(path)
    assert store.alignment is None and store.aligned() is store
    a1 = align(store, real_pool, _fast())
    again = RobotStore.open(path, verify=True)  # the manifest changed, the files did not
    as_json = lambda a: json.loads(json.dumps(a.to_dict()))  # noqa: E731
    assert as_json(again.alignment) == as_json(a1)
    assert again.summary()["alignment"]["pool"]["path"] == str(real_pool.path.resolve())
    with caplog.at_level(logging.WARNING):
        align(again, real_pool, AlignSettings(pool_samples=10_000, robot_frames=800, seed=1))
    assert "replacing the alignment" in caplog.text
    out = subprocess.run([sys.executable, "-m", "simdex", "robot", "info", str(path)],
                         capture_output=True, text=True)
    assert out.returncode == 0 and "alignment to" in out.stdout and "speed ratio" in out.stdout
    out = subprocess.run([sys.executable, "-m", "simdex", "robot", "align", str(path),
                          "--clear"], capture_output=True, text=True)
    assert out.returncode == 0 and RobotStore.open(path).alignment is None


def test_mining_reads_the_aligned_store(human_robot, real_pool, tmp_path, caplog):
    clean, bad, _ = human_robot
    import shutil

    path = tmp_path / "robot"
    shutil.copytree(bad.path, path)
    robot = RobotStore.open(path)
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=15, per_anchor=5,
                     recall=RecallConfig(recall_k=200, use_language=False))
    mine(clean, real_pool, tmp_path / "clean", cfg)
    mine(robot, real_pool, tmp_path / "raw", cfg)
    align(robot, real_pool, _fast())
    info = mine(RobotStore.open(path), real_pool, tmp_path / "aligned", cfg)
    assert info["inputs"]["robot"]["aligned_to"] == str(real_pool.path.resolve())

    def top(run):  # each anchor's Stage II list (its own window, then its neighbours)
        out: dict = {}
        for r in Run.open(tmp_path / run).candidates.to_pylist():
            if r["stage"] == "rank":
                out.setdefault((r["anchor_episode"], r["anchor_frame"]), set()).add(
                    (r["episode"], r["start_frame"]))
        return out

    t_clean, t_raw, t_al = top("clean"), top("raw"), top("aligned")
    overlap = lambda t: np.mean([len(t[k] & t_clean[k]) / 5 for k in t_clean])  # noqa: E731
    assert overlap(t_al) > 0.7 and overlap(t_al) > overlap(t_raw) + 0.2
    raw = mine(RobotStore.open(path), real_pool, tmp_path / "noalign",
               MineConfig(**{**cfg.__dict__, "align": False}))
    assert raw["inputs"]["robot"]["aligned_to"] is None
    # a pool the store was not aligned to: refused naming both, unless allow_stale_align
    other = copy.copy(real_pool)
    other.path = tmp_path / "elsewhere"
    from simdex.cascade.mine import _aligned

    pool_id = {"path": str(other.path), "sha256": "f" * 64}
    with pytest.raises(SimdexError, match="fitted on pool .*; this pool .*elsewhere.* differs"):
        _aligned(RobotStore.open(path), other, pool_id, cfg)
    with caplog.at_level(logging.WARNING):
        _aligned(RobotStore.open(path), other, pool_id,
                 MineConfig(**{**cfg.__dict__, "allow_stale_align": True}))
    assert "applied anyway (--allow-stale-align)" in caplog.text


def test_pool_without_the_robots_hand_is_a_clear_error(human_robot, real_pool):
    _, bad, _ = human_robot
    right_only = copy.copy(real_pool)
    right_only.sample_valid = np.asarray(real_pool.sample_valid) & 2
    with pytest.raises(SimdexError, match="no sample with a valid left hand"):
        fit_alignment(bad, right_only, _fast())


def test_rotation_limit_is_a_warning_and_the_transform_is_kept(real_pool, tmp_path, caplog):
    rot = (0.0, 0.0, math.radians(50))
    big = corrupt_store(real_pool, tmp_path / "big", Corruption("r", "rotation", 50,
                                                                rotation=rot))
    with caplog.at_level(logging.WARNING):
        a = fit_alignment(big, real_pool, AlignSettings(pool_samples=10_000, robot_frames=800,
                                                        rotation_limit_deg=20))
    assert all(h.at_rotation_limit for h in a.hands.values())
    assert all(abs(h.rotation_deg - 20) < 1e-6 for h in a.hands.values())
    assert "reached the rotation limit" in caplog.text and "residual" in caplog.text


def test_scale_bound_warning_says_what_to_check_in_the_data_and_the_file(real_pool, tmp_path,
                                                                         caplog):
    """A robot 3x the human hand size presses on the 0.5 scale bound: the warning names the
    joint units (data) and the tip bodies (file), not the file alone."""
    big = corrupt_store(real_pool, tmp_path / "big", Corruption("s", "scale", 3, scale=3.0))
    with caplog.at_level(logging.WARNING):
        a = fit_alignment(big, real_pool, AlignSettings(pool_samples=10_000, robot_frames=800))
    assert all(h.at_scale_limit for h in a.hands.values())
    text = caplog.text
    assert "reached a scale bound" in text and "Check in the data: the joint units" in text
    assert "Check in the embodiment file: that each tip is the fingertip body" in text


def test_two_tip_hand_is_fitted_rigidly_with_a_bounded_rotation(real_pool):
    """A gripper's two jaw tips: scale kept at 1, rotation within FEW_TIPS_ROTATION_DEG, the
    offset (which the pairs determine) recovered; unconstrained, the same data lets the scale
    drift off 1."""
    from simdex.robot.align import FEW_TIPS_ROTATION_DEG, _pool_states, fit_hand

    fingers = np.array([True, True, False, False, False])  # thumb and index
    y = _pool_states(real_pool, 1, fingers, 20_000, 0)
    x = y[::7][:1500] + np.array([0.04, 0.0, 0.0])  # seen from a wrist named 4 cm off
    a = fit_hand(x, y, AlignSettings())
    assert a.scale == 1.0 and not a.at_scale_limit
    assert a.rotation_deg <= FEW_TIPS_ROTATION_DEG + 1e-6
    assert a.few_tips and "reached the rotation limit" not in a.problems()  # a bound on purpose
    assert np.linalg.norm(np.asarray(a.offset) - [0.04, 0.0, 0.0]) < 0.01  # p' = Qᵀ(p − δ)
    free = fit_hand(x, y, AlignSettings(few_tips_rotation_deg=35.0, few_tips_fixed_scale=False))
    assert free.scale != 1.0 and not free.few_tips


def test_speed_ratio_and_time_scaled_features(real_pool, tmp_path):
    clean = corrupt_store(real_pool, tmp_path / "c", Corruption("c", "clean", 0))
    slow = corrupt_store(real_pool, tmp_path / "s", Corruption("s", "slower", 2, slow=2.0))
    r0 = fit_alignment(clean, real_pool, _fast()).speed_ratio
    r2 = fit_alignment(slow, real_pool, _fast()).speed_ratio
    assert abs(r0 - 1) < 0.05 and abs(r2 / r0 - 2) < 0.1
    assert suggested_time_scales(1.1) == (1.0,)
    assert suggested_time_scales(r2)[0] == 1.0 and suggested_time_scales(r2)[-1] == pytest.approx(
        round(r2 * 20) / 20)
    # a window of the slowed store played 2x faster is the clean window it came from
    ep = 0
    first_c, first_s = clean.column("first_sample")[ep], slow.column("first_sample")[ep]
    frames = np.arange(0, 40, 5)
    a = motion_features(clean, first_c + frames)
    b = motion_features(slow, first_s + 2 * frames, time_scale=2.0)
    assert b.available.all()
    both = (a.valid & b.valid) > 0
    assert both.any()
    diff = np.abs(a.flat - b.flat).max(axis=2)[:, None] if False else np.abs(a.flat - b.flat)
    assert np.median(diff[:, :, :60]) < 2e-4         # speed waveforms, per frame
    assert np.median(diff[:, :, 60:510]) < 0.02       # normalised finger trajectories
    assert np.median(diff[:, :, 510:]) < 2e-3         # wrist path, m
    # near an episode's end the stretched window does not fit: not available
    n = slow.column("n_samples")[ep]
    c = motion_features(slow, np.array([first_s + n - 1]), time_scale=2.0)
    assert not c.available[0]


def test_best_time_scale_picks_each_candidates_best_rate():
    rng = np.random.default_rng(0)
    d1 = rng.random((4, 6))
    r, s = fused_ranks(d1)
    r1, s1, which = best_time_scale([d1])
    assert np.array_equal(r, r1) and np.array_equal(s, s1) and not which.any()
    d2 = d1.copy()
    d2[:, 3] = 0.0  # candidate 3 matches perfectly at the second rate
    _, s2, which = best_time_scale([d1, d2])
    assert which[3] == 1 and s2[3] == 4  # rank 1 in every component
    with pytest.raises(SimdexError):
        MineConfig(time_scales=(1.0, 1.0))
    with pytest.raises(SimdexError):
        MineConfig(time_scales=(0.0,))


def test_mining_with_time_scales_records_the_rate(real_pool, tmp_path):
    slow = corrupt_store(real_pool, tmp_path / "s", Corruption("s", "slower", 2, slow=2.0))
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=20, per_anchor=5,
                     time_scales=(1.0, 2.0), recall=RecallConfig(recall_k=200))
    mine(slow, real_pool, tmp_path / "run", cfg)
    c = Run.open(tmp_path / "run").candidates.to_pylist()
    top = [r["time_scale"] for r in c if r["stage"] == "rank" and r["rank"] == 1]
    assert set(top) <= {1.0, 2.0} and np.mean(np.array(top) == 2.0) > 0.5
    assert all(r["time_scale"] == 1.0 for r in c if r["stage"] == "recall")
    # the default, "auto": no alignment, no speed ratio, as recorded; aligned, the ratio's rates
    auto = MineConfig(stages=("recall", "rank"), anchor_stride=20, per_anchor=5,
                      recall=RecallConfig(recall_k=200))
    assert mine(slow, real_pool, tmp_path / "plain", auto)["time_scales"] == [1.0]
    a = align(slow, real_pool, _fast())
    info = mine(RobotStore.open(slow.path), real_pool, tmp_path / "auto", auto)
    assert info["time_scales"] == list(suggested_time_scales(a.speed_ratio))
    assert len(info["time_scales"]) >= 2 and info["config"]["time_scales"] == "auto"


@pytest.fixture(scope="module")
def shadow_dataset(tmp_path_factory, egodex_root):
    from simdex.synth.robot import synth_robot

    ds = tmp_path_factory.mktemp("shadow4") / "ds"
    synth_robot(ds, egodex=[], root=egodex_root, skills=["press_trigger", "flick"], episodes=1,
                seed=5, video=False, overwrite=True)
    return ds


def test_four_finger_hand_is_compared_on_its_fingers(shadow_dataset, real_pool, tmp_path):
    from simdex.cascade.mine import robot_fingers

    five = RobotStore.import_dataset(shadow_dataset, shadow_dataset / "embodiment",
                                     tmp_path / "five", workers=1)
    four = RobotStore.import_dataset(shadow_dataset, "shadow_four_finger", tmp_path / "four",
                                     workers=1)
    fingers = robot_fingers(four)
    assert fingers is not None and not fingers[:, 4].any() and fingers[:, :4].all()
    assert robot_fingers(five) is None
    for h in range(2):
        assert not np.asarray(four.mask[:, finger_slice(h, 4)]).any()
        assert not np.asarray(four.action[:, finger_slice(h, 4)]).any()
    # the pool is described over the same four fingers, each hand's descriptor unit length
    d = pose_descriptors(real_pool, np.arange(200), fingers=fingers)
    assert not d[:, 12:15].any() and not d[:, 27:30].any()
    n = np.linalg.norm(d[:, :15], axis=1)
    assert np.allclose(n[n > 0], 1, atol=1e-5)
    # the four-finger import mines like the five-finger one with its little fingertip dropped
    dropped = corrupt_store(five, tmp_path / "dropped",
                            Corruption("d", "finger", 1, drop_little=True))
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=10, per_anchor=5,
                     recall=RecallConfig(recall_k=200))
    mine(four, real_pool, tmp_path / "r4", cfg)
    mine(dropped, real_pool, tmp_path / "rd", cfg)
    mine(five, real_pool, tmp_path / "r5", cfg)
    c4 = Run.open(tmp_path / "r4").candidates
    cd = Run.open(tmp_path / "rd").candidates
    c5 = Run.open(tmp_path / "r5").candidates
    assert c4.equals(cd)
    assert not c4.equals(c5)  # the little finger did count before


def test_cli_align_and_time_scales_misuse(tmp_path):
    r = subprocess.run([sys.executable, "-m", "simdex", "mine", "--robot", "x", "--pool", "y",
                        "--out", str(tmp_path / "o"), "--time-scales", "1,9"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "[0.25, 4]" in r.stderr and len(r.stderr.splitlines()) <= 2
    r = subprocess.run([sys.executable, "-m", "simdex", "robot", "align", str(tmp_path / "no"),
                        "--pool", str(tmp_path / "p")], capture_output=True, text=True)
    assert r.returncode == 2 and "no such store" in r.stderr
