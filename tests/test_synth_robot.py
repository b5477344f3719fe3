"""Robot demonstrations retargeted onto the bimanual Shadow hand, and the hand model itself.

Consistency (the check of issue 3): human episode -> IK -> robot joints -> FK -> shared action.
Tolerances and why:

- wrist deltas: copied, so they round-trip to float32 precision (< 1e-5 m and rad);
- fingertips: the FK fingertips, scaled back to the human hand, sit exactly at the IK residual
  from the human's (agreement < 0.05 mm, the float32 state); that residual is the morphology
  gap, not solver error: on the real episode below the median is 3-5 mm, the 95th percentile
  about 17 mm and the largest about 25 mm (the Shadow thumb and the non-hyperextending index
  cannot follow every human pose after one uniform scaling); on reachable targets (FK of robot
  poses) the solver gets within 1 mm.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from simdex.errors import SimdexError
from simdex.layout import delta_slice, tips_slice
from simdex.representation import retarget

REAL = "charge_uncharge_airpods/45.hdf5"  # a short real episode (29 frames), both hands valid


@pytest.fixture(scope="module")
def rt():
    from simdex.synth.robot import RobotRetargeter

    return RobotRetargeter("shadow_bimanual")


@pytest.fixture(scope="module")
def real_record(egodex_root):
    from simdex.sources.egodex import process_episode, read_raw

    return process_episode(read_raw(egodex_root / REAL, egodex_root))


def _fk_action(rt, state: np.ndarray) -> np.ndarray:
    from simdex.robot.kinematics import ForwardKinematics

    fk = ForwardKinematics(rt.emb)
    adr, q = fk.joint_values({"observation.state": state.astype(np.float64)})
    wrist, tips = fk.run(adr, q)
    return retarget(wrist, tips, fk.axes).action


def test_committed_model_is_what_the_builder_makes():
    from simdex.embodiments.shadow_bimanual import build_model as bm

    assert bm.MODEL_PATH.read_text() == bm.build_mjcf()
    assert bm.TOML_PATH.read_text() == bm.build_toml()
    assert (bm.MODEL_PATH.parent / "LICENSE.md").is_file()


def test_embodiment_loads_with_sites_from_the_model(rt):
    emb = rt.emb
    assert set(emb.hands) == {"left", "right"}
    assert emb.hands["right"].tips["thumb"].name == "rh_thtip"
    assert len(rt.state_names) == 60 and len(emb.robot_indices) == 44
    assert np.linalg.det(rt.axes[0]) == pytest.approx(-1) and np.linalg.det(rt.axes[1]) == \
        pytest.approx(1)
    assert 1.0 < rt.scale < 1.15  # the Shadow hand is a little larger than a human's


def test_left_hand_is_the_mirror_of_the_right(rt):
    rng = np.random.default_rng(0)
    q = rng.uniform(rt.ik.lo, rt.ik.hi)
    k = len(q) // 2
    q[:k] = q[k:]  # the same joint angles on both hands
    tips = rt.ik.local_tips(q)
    assert np.abs(tips[0] - tips[1] * [-1, 1, 1]).max() < 1e-9


def test_ik_reaches_reachable_targets(rt):
    """Targets made by FK of a smooth robot trajectory are reached to within 1 mm."""
    rng = np.random.default_rng(1)
    lo, hi = rt.ik.lo, rt.ik.hi
    a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
    qs = a + np.linspace(0, 1, 40)[:, None] * (b - a)
    targets = np.stack([rt.ik.local_tips(q) for q in qs])
    res = rt.ik.solve(targets)
    assert np.nanmax(res.residual) < 1e-3
    assert res.frames_per_s > 20
    m = rt.model
    lim = m.jnt_limited.astype(bool)
    qpos = res.qpos[:, m.jnt_qposadr[lim]]
    assert (qpos >= m.jnt_range[lim, 0] - 1e-9).all() and (qpos <= m.jnt_range[lim, 1] + 1e-9).all()


def test_consistency_real_episode(rt, real_record):
    """human -> IK -> joints -> FK -> shared action is close to the human's own."""
    rec = real_record
    ep = rt.retarget(rec)
    assert ep.state.shape == (rec.n_frames, 60) and ep.state.dtype == np.float32
    assert np.array_equal(ep.action[:-1], ep.state[1:]) and np.array_equal(ep.action[-1],
                                                                            ep.state[-1])
    robot = _fk_action(rt, ep.state)
    for h, bit in enumerate((1, 2)):
        ok = (rec.valid & bit) > 0
        assert ok.all()
        both = ok[:-1] & ok[1:]
        d_err = np.abs(robot[:-1, delta_slice(h)] - rec.action[:-1, delta_slice(h)])[both]
        assert d_err.max() < 1e-5
        diff = (robot[:, tips_slice(h)] / rt.scale - rec.action[:, tips_slice(h)])
        dist = np.linalg.norm(diff.reshape(-1, 5, 3), axis=2)  # (n, 5) m, human scale
        assert np.abs(dist - ep.residual[:, h]).max() < 5e-5  # FK lands where IK said
        mm = dist * 1000
        assert np.median(mm) < 8 and np.percentile(mm, 95) < 25 and mm.max() < 40
    # the wrist joints are held: the wrist pose is copied whole by the mount chain
    wr = [i for i, n in enumerate(rt.state_names) if "WRJ" in n]
    assert np.all(ep.state[:, wr] == 0)


def test_hand_never_tracked_rests(rt, egodex_root):
    from simdex.sources.egodex import process_episode, read_raw

    rec = process_episode(read_raw(egodex_root / "sort_beads/9.hdf5", egodex_root))
    assert not (rec.valid & 1).any()  # the left hand is lost for the whole episode
    ep = rt.retarget(rec)
    left = ep.state[:, 6:30]
    assert np.allclose(left, left[0]) and np.isnan(ep.residual[:, 0]).all()
    assert np.isfinite(ep.residual[:, 1]).all()


def test_synth_robot_dataset(tmp_path, egodex_root):
    from simdex.robot.embodiment import Embodiment
    from simdex.sources.lerobot import LeRobotDataset, feature_array
    from simdex.synth.robot import synth_robot

    kw = dict(egodex=[egodex_root / "basic_pick_and_place/0.hdf5",
                      egodex_root / "lock_unlock_key/9.hdf5"],  # 22 frames: skipped
              root=egodex_root, skills=["pinch_grasp", "handover"], episodes=1, seed=3)
    rep = synth_robot(tmp_path / "a", **kw)
    assert rep.n_episodes == 3 and len(rep.errors) == 1 and "shorter" in rep.errors[0][1]
    assert rep.ik_frames_per_s > 20 and rep.residual_mm["median"] < 15
    ds = LeRobotDataset.open(tmp_path / "a")
    assert ds.version == "v3.0" and ds.info["robot_type"] == "shadow_bimanual"
    assert ds.episodes[0].task == "Pick up a black stapler from the metal table and place it in " \
                                  "the box lid."
    assert ds.features["observation.state"]["names"][30] == "rh_mount_x"
    t = ds.episode_table(2)
    state, action = feature_array(t, "observation.state"), feature_array(t, "action")
    assert state.shape[1] == 60 and np.array_equal(action[:-1], state[1:])
    emb = Embodiment.load(tmp_path / "a" / "embodiment" / "shadow_bimanual.toml")
    assert emb.name == "shadow_bimanual" and (tmp_path / "a/embodiment/LICENSE.md").is_file()
    prov = json.loads((tmp_path / "a" / "simdex_synth.json").read_text())
    assert [e["source"] for e in prov["episodes"]][1:] == ["skill:pinch_grasp/0",
                                                           "skill:handover/0"]
    assert [e["task"] for e in prov["episodes"]][1:] == ["pinch_grasp", "handover"]
    rep2 = synth_robot(tmp_path / "b", **kw)  # deterministic for a fixed seed
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    assert rep2.n_frames == rep.n_frames


def test_cli_bad_inputs(tmp_path, egodex_root, capsys):
    from simdex.cli import synth_robot as cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    bad = tmp_path / "broken.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    out = tmp_path / "ds"
    args = parser.parse_args(["robot", "--from-egodex", str(bad),
                              str(egodex_root / "open_close/1.hdf5"), "--out", str(out), "--json"])
    assert args.func(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["n_episodes"] == 1 and rep["errors"][0][0] == str(bad)
    args = parser.parse_args(["robot", "--skills", "no_such_skill", "--out", str(out)])
    with pytest.raises(SimdexError, match="already exists"):
        args.func(args)
    args = parser.parse_args(["robot", "--skills", "no_such_skill", "--out",
                              str(tmp_path / "ds2")])
    with pytest.raises(SimdexError, match="unknown skill"):
        args.func(args)
    assert not (tmp_path / "ds2").exists()
