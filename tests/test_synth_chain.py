"""``synth robot`` for arms: whole-chain IK on ALOHA (MJCF, grippers) and G1 + Inspire (URDFs,
bodies only), checked by forward kinematics of the written joint values.

Tolerances and why: the wrist targets of the synthetic skills lie inside the arms' workspaces
(the mapping of :mod:`simdex.synth.robot_chain`), so the arm reaches them to well under a
millimetre and a degree at the median (5 mm / 3° at the 95th percentile leave room for the
moments an arm must turn through a joint limit); FK of the float32 state lands on the reached
wrist to 1 mm.
A gripper cannot place two jaw pads where a human thumb and index are (one opening, a different
geometry), so its fingertip residual is large; what must hold is that it opens as the human
pinch opens.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import simdex
from simdex.cascade.mine import MineConfig, mine
from simdex.cli import main
from simdex.layout import tips_slice
from simdex.robot import ForwardKinematics, RobotStore

EPISODE = "basic_pick_and_place/1.hdf5"  # real, 160 frames, both hands


def _records(skills, seed=0):
    from simdex.synth.robot import _human_sources

    return [rec for _, rec in _human_sources([], None, skills, 1, seed)]


def _fk_wrists(rt, state: np.ndarray) -> np.ndarray:
    """World wrist poses (n, 2, 4, 4) of written states, by the import's own FK."""
    fk = ForwardKinematics(rt.emb)
    adr, q = fk.joint_values({rt.state_feature: state.astype(np.float64)})
    wrist, _ = fk.run(adr, q)
    return wrist


@pytest.fixture(scope="module")
def aloha():
    from simdex.synth.robot import make_retargeter
    from simdex.synth.robot_chain import ChainRetargeter

    rt = make_retargeter("aloha")
    assert isinstance(rt, ChainRetargeter)
    return rt


def _check_chain(rt, rec, q=95, pos_mm=5.0, rot_deg=3.0):
    ep = rt.retarget(rec)
    state = ep.state.astype(np.float64)
    v = state[:, rt.ik.indices]
    assert (v >= rt.ik.lo - 1e-6).all() and (v <= rt.ik.hi + 1e-6).all()  # joint limits
    err = rt.last_wrist_error
    assert np.median(err[..., 0]) < 1e-3 and np.percentile(err[..., 0], q) < pos_mm * 1e-3
    assert np.degrees(np.percentile(err[..., 1], q)) < rot_deg
    targets = np.stack([rt._targets(rec, h, (rec.valid & b) > 0)[0]
                        for h, b in enumerate((1, 2))], axis=1)
    # FK of the written values (base = world for ALOHA; the G1 pelvis is the world origin)
    wrist = _fk_wrists(rt, ep.state)
    reached = np.linalg.norm(wrist[..., :3, 3] - targets[..., :3, 3], axis=-1)
    assert np.abs(reached - err[..., 0]).max() < 1e-3
    return ep


def test_aloha_arms_follow_the_wrists_and_the_gripper_the_pinch(aloha):
    rt = aloha
    assert len(rt.ik.arm_vars) == 12 and len(rt.ik.finger_vars) == 2  # 6 + 6, one per gripper
    assert np.allclose(rt.facing[:, 0], [0, 1, 0])  # the arms face each other along x
    gap = np.linalg.norm(rt.centers[0] - rt.centers[1])
    assert 0.25 < gap < 0.6  # about as far apart as human wrists, not 8 cm
    rec = _records(["pinch_grasp"])[0]
    ep = _check_chain(rt, rec)
    p = rec.action[:, tips_slice(1)].reshape(-1, 5, 3)
    aperture = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    assert np.corrcoef(aperture, ep.state[:, 13])[0, 1] > 0.5  # right gripper value


def test_g1_urdf_without_sites(egodex_root):
    from simdex.sources.egodex import process_episode, read_raw
    from simdex.synth.robot import make_retargeter
    from simdex.synth.robot_chain import ChainRetargeter

    rt = make_retargeter("g1_inspire")
    assert isinstance(rt, ChainRetargeter)
    assert len(rt.ik.arm_vars) == 14 and len(rt.ik.finger_vars) == 12
    assert (0.5 < rt.arm_scale).all() and (rt.arm_scale < 1).all()  # a shorter arm
    # a real episode the G1's shorter arms can follow (in basic_pick_and_place/0 the right
    # hand reaches across the body, beyond them, in half the frames: 10 cm at the 95th
    # percentile there)
    rec = process_episode(read_raw(egodex_root / EPISODE, egodex_root))
    ep = _check_chain(rt, rec)
    res = ep.residual[np.isfinite(ep.residual)] * 1000
    assert np.median(res) < 30  # human-scale mm: the Inspire hand's six joints follow


def test_synth_robot_aloha_imports_and_mines(real_pool, tmp_path, capsys):
    """The target of issue 42: ``simdex synth robot --embodiment aloha`` imports and mines."""
    ds = tmp_path / "ds"
    assert main(["synth", "robot", "--embodiment", "aloha", "--skills", "pinch_grasp", "wipe",
                 "--episodes", "1", "--out", str(ds)]) == 0
    assert "wrote" in capsys.readouterr().out
    # the model travels with its licence (Apache-2.0) and README
    shipped = Path(simdex.__file__).parent / "embodiments" / "aloha" / "LICENSE"
    assert (ds / "embodiment" / "LICENSE").read_bytes() == shipped.read_bytes()
    robot = RobotStore.import_dataset(ds, "aloha", tmp_path / "robot", workers=1)
    assert robot.n_episodes == 2 and (np.asarray(robot.valid) == 3).all()
    names = robot.manifest["settings"]["robot_names"]["state"]
    assert names[0] == "vx300s_left/waist" and names[6] == "vx300s_left/left_finger"
    run = mine(robot, real_pool, tmp_path / "run",
               MineConfig(anchor_stride=30, stages=("recall", "rank"), threads=1))
    assert run["counts"]["mined"] > 0


def test_floating_urdf_hands_keep_the_human_wrist_positions():
    """LEAP on floating mounts (URDF, wrist bodies, no six mount_* joints): chain IK drives
    the mount joints too, and the wrists go where the human's are (no arm to map into)."""
    from simdex.synth.robot import BODY_TO_BASE, make_retargeter
    from simdex.synth.robot_chain import HUMAN_WRIST_CENTER, ChainRetargeter

    rt = make_retargeter("leap_bimanual")
    assert isinstance(rt, ChainRetargeter) and (rt.arm_scale == 1).all()
    for h, side in enumerate(("left", "right")):
        want = BODY_TO_BASE @ np.asarray(HUMAN_WRIST_CENTER[side]) + rt.config.base_offset
        assert np.allclose(rt.centers[h], want)
    ep = _check_chain(rt, _records(["pour"])[0])
    assert np.median(ep.residual[np.isfinite(ep.residual)]) * 1000 < 15  # four fingers follow
