"""The built-in ALOHA and LEAP embodiments (rest pose, import, mining) and the embodiment core's
bad-input cases: missing names, degenerate wrist frames, frames from a body's axes, widths."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from simdex.cli import main
from simdex.errors import InputError
from simdex.layout import FINGERS, HANDS, tips_slice
from simdex.robot import Embodiment, ForwardKinematics, RobotStore
from simdex.robot.embodiment import BUILTIN_DIR, EmbodimentError, check_frame

TASKS = ("pick up the red cube and place it in the box", "open the lid of the box")


# ---------------------------------------------------------------------------------------------
# A small LeRobot dataset in an embodiment's own joint layout.


def joint_motion(emb: Embodiment, n: int, fps: float, seed: int) -> np.ndarray:
    """``observation.state`` (n, width) float32 moving every mapped joint smoothly about the
    rest pose: limited joints over a third of their range, unlimited (mount) slides 4 cm and
    hinges 0.3 rad, each at its own slow rate; the value written is the model value mapped
    back through the joint's ``scale`` and ``offset``."""
    import mujoco

    fk = ForwardKinematics(emb)
    m = fk.model
    rng = np.random.default_rng(seed)
    width = 1 + max(j.index for h in emb.hands.values() for j in h.joints)
    state = np.zeros((n, width))
    t = np.arange(n) / fps
    base = {"x": 0.3, "y": 0.0, "z": 0.1}  # mount rest positions (metres)
    for hand in emb.hands.values():
        for j in hand.joints:
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j.joint)
            rest = fk.q_rest[m.jnt_qposadr[jid]]
            phase, freq = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 0.7)
            if m.jnt_limited[jid]:
                lo, hi = m.jnt_range[jid]
                mid = np.clip(rest, lo + (hi - lo) / 6, hi - (hi - lo) / 6)
                q = np.clip(mid + (hi - lo) / 6 * np.sin(2 * np.pi * freq * t + phase), lo, hi)
            else:
                slide = int(m.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE)
                axis = j.joint[-1]
                start = (base.get(axis, 0.0) + (0.2 if hand.side == "left" else -0.2) *
                         (axis == "y")) if slide else 0.0
                q = start + (0.04 if slide else 0.3) * np.sin(2 * np.pi * freq * t + phase)
            state[:, j.index] = (q - j.offset) / j.scale
    return state.astype(np.float32)


def write_dataset(root: Path, emb: Embodiment, fps: int = 30, episodes: int = 2,
                  frames: int = 120, names: list[str] | None = None) -> Path:
    """A LeRobot v3.0 dataset of ``episodes`` episodes in ``emb``'s joint layout: the state
    from :func:`joint_motion`, the action the next state."""
    from simdex.sources.lerobot_write import write_lerobot_v30

    eps = []
    for e in range(episodes):
        s = joint_motion(emb, frames, fps, seed=e)
        eps.append({"observation.state": s, "action": np.concatenate([s[1:], s[-1:]])})
    width = eps[0]["observation.state"].shape[1]
    ft = {"dtype": "float32", "shape": [width], "names": {"motors": names} if names else None}
    write_lerobot_v30(root, eps, {"observation.state": ft, "action": dict(ft)}, fps,
                      [TASKS[e % len(TASKS)] for e in range(episodes)], robot_type=emb.name)
    return root


def rest_tips(emb: Embodiment) -> dict[str, dict[str, np.ndarray]]:
    """Per hand, the rest-pose fingertips in the canonical wrist frame (metres)."""
    fk = ForwardKinematics(emb)
    out = {}
    for hand in emb.hands.values():
        _, tips, _ = fk.rest_points(hand)
        M = fk.axes[HANDS.index(hand.side)]
        out[hand.side] = {f: M.T @ p for f, p in tips.items()}  # M orthogonal: Mᵀ native
    return out


# ---------------------------------------------------------------------------------------------
# Rest pose.


def test_aloha_rest_pose_tips_in_front_of_the_wrist():
    emb = Embodiment.load("aloha")
    assert check_frame(emb) == []
    fk = ForwardKinematics(emb)
    assert np.linalg.det(fk.axes[0]) == pytest.approx(-1) and \
        np.linalg.det(fk.axes[1]) == pytest.approx(1)  # the left hand is the mirror
    assert fk.tip_mask.tolist() == [[True, True, False, False, False]] * 2
    for side, tips in rest_tips(emb).items():
        assert sorted(tips) == ["index", "thumb"], side
        for f, p in tips.items():
            # 14.9 cm ahead along +forward, on the axis: the jaws at rest nearly closed
            assert 0.12 < p[0] < 0.18 and abs(p[1]) < 0.005 and abs(p[2]) < 0.01, (side, f, p)
        assert tips["thumb"][2] > tips["index"][2]  # the two-finger convention: thumb on +z


def test_aloha_gripper_value_opens_the_jaws_along_z():
    emb = Embodiment.load("aloha")
    fk = ForwardKinematics(emb)
    s = np.zeros((2, 14))
    s[1, [6, 13]] = 1.0  # gripper fully open
    adr, q = fk.joint_values({"observation.state": s})
    from simdex.representation import retarget

    r = retarget(*fk.run(adr, q), fk.axes)
    for h in range(2):
        t = r.action[:, tips_slice(h)].reshape(2, 5, 3)
        gap = t[:, 0, 2] - t[:, 1, 2]  # thumb z − index z
        assert abs(gap[0]) < 0.002 and 0.07 < gap[1] < 0.09, gap


def test_leap_rest_pose_tips_and_mirror():
    emb = Embodiment.load("leap_bimanual")
    assert check_frame(emb) == []
    tips = rest_tips(emb)
    for side, t in tips.items():
        assert sorted(t) == ["index", "middle", "ring", "thumb"], side  # little masked
        for f in ("index", "middle", "ring"):
            assert 0.20 < t[f][0] < 0.25 and np.linalg.norm(t[f]) < 0.25, (side, f, t[f])
        # the index side is +z, 4-5 cm between neighbouring fingers
        assert t["index"][2] - t["middle"][2] == pytest.approx(0.045, abs=0.005)
        assert t["middle"][2] - t["ring"][2] == pytest.approx(0.045, abs=0.005)
        assert abs(t["middle"][2]) < 0.005
        assert t["thumb"][2] > 0.12 and t["thumb"][0] > 0  # splayed out at the URDF's zero
    for f in tips["left"]:  # the left hand, mirrored, reads like the right
        assert np.allclose(tips["left"][f], tips["right"][f], atol=0.015), f


# ---------------------------------------------------------------------------------------------
# Import and mining.


@pytest.fixture(scope="module")
def aloha_store(tmp_path_factory):
    """Two ALOHA episodes at 50 fps (as LeRobot's ALOHA datasets), imported."""
    tmp = tmp_path_factory.mktemp("aloha")
    emb = Embodiment.load("aloha")
    ds = write_dataset(tmp / "ds", emb, fps=50, frames=200)
    return RobotStore.import_dataset(ds, "aloha", tmp / "robot", workers=1)


@pytest.fixture(scope="module")
def leap_store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("leap")
    ds = write_dataset(tmp / "ds", Embodiment.load("leap_bimanual"), frames=150)
    return RobotStore.import_dataset(ds, "leap_bimanual", tmp / "robot", workers=1)


def _check_store(store: RobotStore, fingers: list[str], n_frames: int, n_robot: int):
    assert store.n_episodes == 2 and store.n_frames == n_frames
    action = np.asarray(store.action)
    mask = np.asarray(store.mask)
    assert np.isfinite(action).all() and (np.asarray(store.valid) == 3).all()
    for h in range(2):
        t = action[:, tips_slice(h)].reshape(-1, 5, 3)
        m = mask[:, tips_slice(h)].reshape(-1, 5, 3)
        for k, f in enumerate(FINGERS):
            assert m[:, k].all() == (f in fingers) and m[:, k].any() == (f in fingers), f
            if f in fingers:  # hand-sized, in front of the wrist (LEAP's thumb splays), moving
                assert (np.linalg.norm(t[:, k], axis=1) < 0.3).all()
                assert (t[:, k, 0] > (-0.1 if f == "thumb" else 0.05)).all(), f
                assert t[:, k].std(axis=0).max() > 0.002
            else:
                assert (t[:, k] == 0).all()
    assert mask[:, -46:].sum(axis=1).tolist() == [n_robot] * n_frames


def test_aloha_import(aloha_store):
    # 200 frames at 50 fps resample to 120 at 30 Hz
    _check_store(aloha_store, ["thumb", "index"], 2 * 120, 14)


def test_leap_import(leap_store):
    _check_store(leap_store, ["thumb", "index", "middle", "ring"], 2 * 150, 32)


@pytest.mark.parametrize("which", ["aloha_store", "leap_store"])
def test_mining_run(which, request, real_pool, tmp_path):
    from simdex.cascade.mine import MineConfig, mine
    from simdex.cascade.run import Run

    store = request.getfixturevalue(which)
    info = mine(store, real_pool, tmp_path / "run",
                MineConfig(anchor_stride=30, batch=64, stages=("recall", "rank")))
    run = Run.open(tmp_path / "run")
    assert info["counts"]["anchors"] > 0 and info["counts"]["robot_episodes"] == 2
    samples = np.asarray(run.samples())
    assert 0 < len(samples) == run.mined.num_rows == info["counts"]["mined"]
    assert (samples >= 0).all() and (samples < real_pool.n_samples).all()
    assert len(set(run.mined.column("task").to_pylist())) > 1  # more than one human task


# ---------------------------------------------------------------------------------------------
# Bad input.


def _copy(name: str, tmp_path: Path) -> tuple[Path, str]:
    folder = tmp_path / name
    shutil.copytree(BUILTIN_DIR / name, folder)
    toml = next(folder.glob("*.toml"))
    return toml, toml.read_text()


def _load(toml: Path, text: str, name: str) -> ForwardKinematics:
    p = toml.with_name(name)
    p.write_text(text)
    return ForwardKinematics(Embodiment.load(p))


def test_missing_names_give_the_nearest(tmp_path):
    toml, text = _copy("aloha", tmp_path)
    with pytest.raises(InputError, match=r"field hands.left.wrist: body 'vx300s_left/gripper_lnk' "
                                         r"is not in the model \(nearest: 'vx300s_left/gripper_li"):
        _load(toml, text.replace('"vx300s_left/gripper_link"', '"vx300s_left/gripper_lnk"'),
              "a.toml")
    with pytest.raises(InputError, match=r"joint 'vx300s_right/wrist_rotat' is not in the model "
                                         r"\(nearest: 'vx300s_right/wrist_rotate'"):
        _load(toml, text.replace('"vx300s_right/wrist_rotate"', '"vx300s_right/wrist_rotat"'),
              "b.toml")
    toml, text = _copy("leap_bimanual", tmp_path)
    with pytest.raises(InputError, match=r"field attach: body 'lh_mont' is not in "
                                         r"leap_bimanual.xml \(nearest: 'lh_mount'"):
        _load(toml, text.replace('parent = "lh_mount"', 'parent = "lh_mont"'), "c.toml")
    with pytest.raises(InputError, match=r"body 'rh_ring_tip' is not in the model \(nearest: "
                                         r"'rh_ring_tip_head'"):
        _load(toml, text.replace('"rh_ring_tip_head"', '"rh_ring_tip"'), "d.toml")


def test_knuckles_on_the_jaws_fail_at_load(tmp_path):
    """The natural gripper mistake: knuckles on the two jaws, which coincide at rest."""
    toml, text = _copy("aloha", tmp_path)
    p = "vx300s_left/"
    jaws = (f'knuckles = {{ middle = {{ body = "{p}left_finger_link" }}, index = {{ body = '
            f'"{p}left_finger_link" }}, little = {{ body = "{p}right_finger_link" }} }}')
    bad = text.replace('frame = { forward = "x", palm_normal = "-z" }', jaws, 1)
    with pytest.raises(EmbodimentError, match=r"hands.left: knuckles middle and index coincide"):
        _load(toml, bad, "jaws.toml")
    # robot check's view: the same finding, without raising
    (tmp_path / "aloha" / "jaws.toml").write_text(bad)
    emb = Embodiment.load(tmp_path / "aloha" / "jaws.toml")
    found = check_frame(emb)
    assert [(f.severity, f.code, f.hand) for f in found] == [("error", "degenerate_frame",
                                                              "left")]
    # robot import fails at load, one line, exit 2, before any episode is read
    ds = write_dataset(tmp_path / "ds", Embodiment.load("aloha"), frames=40, episodes=1)
    code = main(["robot", "import", str(ds), "--embodiment", str(tmp_path / "aloha/jaws.toml"),
                 "--out", str(tmp_path / "robot"), "--workers", "1"])
    assert code == 2 and not (tmp_path / "robot" / "manifest.json").exists()


def test_wrist_on_the_knuckle_row_fails_at_load(tmp_path):
    """LEAP with wrist = palm_lower, whose origin sits on the knuckle row (issue 42)."""
    toml, text = _copy("leap_bimanual", tmp_path)
    bad = text.replace('wrist = { body = "rh_base" }', 'wrist = { body = "rh_palm_lower" }')
    with pytest.raises(EmbodimentError, match=r"hands.right: the wrist is \d\.\d cm from the "
                                              r"knuckle row"):
        _load(toml, bad, "palm.toml")
    emb = Embodiment.load(toml.with_name("palm.toml"))
    assert [f.code for f in check_frame(emb) if f.severity == "error"] == ["wrist_on_knuckle_row"]
    # the same with the knuckles on the mcp links, as the TOML had them
    mcp = bad.replace('"rh_pip_2"', '"rh_mcp_joint_2"').replace('"rh_pip"', '"rh_mcp_joint"') \
        .replace('"rh_pip_3"', '"rh_mcp_joint_3"')
    with pytest.raises(EmbodimentError, match="knuckle row"):
        _load(toml, mcp, "mcp.toml")


def test_collinear_knuckles_fail_at_load(tmp_path):
    toml, text = _copy("leap_bimanual", tmp_path)
    # all three knuckles along the middle finger: their line runs along the wrist's forward
    bad = text.replace('knuckles = { middle = { body = "rh_pip_2" }, index = { body = "rh_pip" }, '
                       'ring = { body = "rh_pip_3" } }',
                       'knuckles = { middle = { body = "rh_dip_2" }, index = { body = '
                       '"rh_middle_tip_head" }, ring = { body = "rh_pip_2" } }')
    assert bad != text
    with pytest.raises(EmbodimentError, match=r"hands.right: the knuckles are collinear"):
        _load(toml, bad, "line.toml")


def test_four_finger_knuckles_and_frame_fields(tmp_path):
    toml, text = _copy("leap_bimanual", tmp_path)
    # ring stands in for little; neither is an error naming both
    bad = text.replace(', ring = { body = "rh_pip_3" }', "")
    with pytest.raises(InputError, match=r"hands.right.knuckles: needs middle, index and little "
                                         r"\(or ring\)"):
        _load(toml, bad, "a.toml")
    toml, text = _copy("aloha", tmp_path)
    for frame, msg in [('{ forward = "x", palm_normal = "-x" }', "the same axis"),
                       ('{ forward = "w", palm_normal = "z" }', "not a signed axis"),
                       ('{ forward = "x", palm = "z" }', "unknown keys"),
                       ('{ body = "vx300s_left/gripper_lnk", forward = "x", palm_normal = "z" }',
                        r"field hands.left.frame: body 'vx300s_left/gripper_lnk' is not in the "
                        r"model \(nearest")]:
        with pytest.raises(InputError, match=msg):
            _load(toml, text.replace('{ forward = "x", palm_normal = "-z" }', frame, 1), "b.toml")
    both = text.replace('frame = { forward = "x", palm_normal = "-z" }',
                        'frame = { forward = "x", palm_normal = "-z" }\nknuckles = { middle = '
                        '{ body = "vx300s_left/gripper_link" } }', 1)
    with pytest.raises(InputError, match="give knuckles or frame, not both"):
        _load(toml, both, "c.toml")


def test_frame_body_axes_and_flipped_palm_normal(tmp_path):
    """A frame read off another body's axes equals the wrist's own when that body is the wrist;
    a flipped palm normal puts the thumb jaw on −z: it loads, with a warning saying so."""
    toml, text = _copy("aloha", tmp_path)
    same = _load(toml, text.replace('frame = { forward = "x", palm_normal = "-z" }',
                                    'frame = { body = "vx300s_left/gripper_link", forward = "x", '
                                    'palm_normal = "-z" }', 1), "a.toml")
    assert np.allclose(same.axes, ForwardKinematics(Embodiment.load("aloha")).axes)
    flipped = _load(toml, text.replace('frame = { forward = "x", palm_normal = "-z" }',
                                       'frame = { forward = "x", palm_normal = "z" }', 1), "b.toml")
    assert [(f.severity, f.code, f.hand) for f in flipped.findings] == [("warn", "thumb_side",
                                                                         "left")]
    assert np.allclose(flipped.axes[0][:, 1], -same.axes[0][:, 1])  # y flipped ...
    assert np.allclose(flipped.axes[0][:, 2], -same.axes[0][:, 2])  # ... and so z


def test_massless_urdf_links_get_default_inertials(tmp_path):
    """A moving URDF link without an inertial: MuJoCo refuses it as is, simdex's loader gives it
    a small default (forward kinematics needs no inertia)."""
    import re

    import mujoco

    toml, text = _copy("leap_bimanual", tmp_path)
    urdf = toml.with_name("leap_hand_right.urdf")
    # drop the inertial of the moving link "pip" (and, for the raw compile, every mesh)
    src = re.sub(r'(<link name="pip">.*?)<inertial>.*?</inertial>', r"\1", urdf.read_text(),
                 count=1, flags=re.S)
    urdf.write_text(src)
    raw = re.sub(r"<(visual|collision)>.*?</\1>", "", src, flags=re.S)
    raw = re.sub(r"<mujoco>.*?</mujoco>", "", raw, flags=re.S)
    with pytest.raises(ValueError, match="mass and inertia of moving bodies"):
        mujoco.MjModel.from_xml_string(raw)
    fk = ForwardKinematics(Embodiment.load(toml))
    import mujoco as mj

    pip = mj.mj_name2id(fk.model, mj.mjtObj.mjOBJ_BODY, "rh_pip")
    assert 0 < fk.model.body_mass[pip] <= 1e-3


def test_feature_narrower_than_a_joint_index(tmp_path, capsys):
    emb = Embodiment.load("aloha")
    ds = write_dataset(tmp_path / "ds", emb, frames=40, episodes=1)
    narrow = tmp_path / "narrow"
    from simdex.sources.lerobot import LeRobotDataset, feature_array
    from simdex.sources.lerobot_write import write_lerobot_v30

    t = LeRobotDataset.open(ds).episode_table(0)
    s = feature_array(t, "observation.state")[:, :7].astype(np.float32)
    ft = {"dtype": "float32", "shape": [7], "names": None}
    write_lerobot_v30(narrow, [{"observation.state": s, "action": s}],
                      {"observation.state": ft, "action": dict(ft)}, 30, [TASKS[0]])
    with pytest.raises(InputError, match=r"feature 'observation.state' is 7 wide; "
                                         r"hands.right.joints\[0\] \(vx300s_right/waist\) reads "
                                         r"index 7"):
        emb.check_widths({"observation.state": 7, "action": 7}, str(narrow))
    code = main(["robot", "import", str(narrow), "--embodiment", "aloha", "--out",
                 str(tmp_path / "robot"), "--workers", "1"])
    err = [e for e in capsys.readouterr().err.splitlines() if e.startswith("simdex: error")]
    assert code == 2 and len(err) == 1  # one line, before any episode is read
    assert "feature 'observation.state' is 7 wide; hands.right.joints[0]" in err[0]
    assert str(narrow) in err[0]


def test_axes_from_directions_match_the_knuckle_rule():
    """A frame from forward and palm-normal directions is the frame knuckles along those axes
    give: right-handed for the right hand, the mirror for the left."""
    from simdex.representation import axes_from_directions, canonical_axes

    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))  # a proper rotation: the native axes of some wrist body
    fwd, normal = Q[:, 0], Q[:, 1]
    for side, z_sign in (("right", 1.0), ("left", -1.0)):
        M = axes_from_directions(fwd, normal + 0.3 * fwd, side)  # normal made orthogonal
        assert np.allclose(M[:, 0], fwd) and np.allclose(M[:, 1], normal)
        assert np.linalg.det(M) == pytest.approx(z_sign)
        z = M[:, 2]  # knuckles: middle ahead, index on +z, little on −z
        K = canonical_axes(0.09 * fwd, 0.09 * fwd + 0.02 * z, 0.09 * fwd - 0.04 * z, side)
        assert np.allclose(K, M)


POSES = """name = "poses_hand"
kinematics = "poses"
[robot_dims]
action = {{ feature = "action", indices = [0] }}
state = {{ feature = "observation.state", indices = [0] }}
[hands.right]
tips = {{ index = {{ feature = "poses", index = 6 }} }}
{frame}
[hands.right.wrist]
position = {{ feature = "poses", index = 0 }}
rotation = {{ feature = "poses", index = 3, format = "rotvec" }}
"""


def test_poses_constant_knuckles_checked_at_load_and_frame_from_wrist_axes(tmp_path):
    from simdex.representation import axes_from_directions
    from simdex.robot.kinematics import poses_from_columns

    p = tmp_path / "a.toml"
    p.write_text(POSES.format(frame="knuckles = { middle = [0.09, 0, 0], index = [0.09, 0, 0], "
                                    "little = [0.08, 0, -0.04] }"))
    with pytest.raises(EmbodimentError, match="hands.right: knuckles middle and index coincide"):
        Embodiment.load(p)
    p.write_text(POSES.format(frame='frame = { forward = "z", palm_normal = "-x" }'))
    emb = Embodiment.load(p)
    cols = {"poses": np.zeros((4, 9)), "observation.state": np.zeros((4, 1))}
    cols["poses"][:, 8] = 0.1  # the index tip 10 cm along the wrist's z: forward
    _, tips, axes, mask = poses_from_columns(emb, cols)
    M = axes_from_directions(np.array([0, 0, 1.0]), np.array([-1.0, 0, 0]), "right")
    assert np.allclose(axes[1], M) and mask[1].tolist() == [False, True, False, False, False]
    assert np.allclose(M.T @ tips[0, 1, 1], [0.1, 0, 0])  # in front, in the canonical frame
