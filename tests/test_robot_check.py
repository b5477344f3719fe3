"""``simdex robot check``: the real G1 + Inspire embodiment and dataset pass; each broken variant
(a copy of the TOML or of the dataset, edited in one place) fails or warns with a named reason."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from simdex.cli import main
from simdex.robot.check import HUMAN_TIP_RANGE, check_embodiment, human_tip_range
from simdex.robot.embodiment import BUILTIN_DIR

REPO = Path(__file__).resolve().parents[1]
G1_DATA = REPO / "data" / "g1_inspire_pick_bottle"
G1_EMB = BUILTIN_DIR / "g1_inspire"
EPISODES = (0, 1, 2)


def _variant(tmp: Path, name: str, old: str, new: str, count: int = 1) -> Path:
    """A copy of the G1 embodiment folder whose TOML has ``old`` replaced by ``new``."""
    dst = tmp / name
    shutil.copytree(G1_EMB, dst)
    toml = dst / "embodiment.toml"
    text = toml.read_text()
    assert text.count(old) >= count, old
    toml.write_text(text.replace(old, new, count))
    return toml


@pytest.fixture(scope="module")
def small_g1(tmp_path_factory) -> Path:
    """The first three G1 episodes (meta and parquet, no video)."""
    root = tmp_path_factory.mktemp("g1_small") / "ds"
    (root / "meta").mkdir(parents=True)
    for f in ("info.json", "tasks.jsonl"):
        shutil.copy(G1_DATA / "meta" / f, root / "meta" / f)
    lines = (G1_DATA / "meta" / "episodes.jsonl").read_text().splitlines()
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines[:len(EPISODES)]) + "\n")
    for i in EPISODES:
        rel = Path("data") / "chunk-000" / f"episode_{i:06d}.parquet"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(G1_DATA / rel, root / rel)
    return root


@pytest.fixture(scope="module")
def g1_check(real_pool, tmp_path_factory):
    out = tmp_path_factory.mktemp("check") / "g1.png"
    return check_embodiment("g1_inspire", dataset=G1_DATA, pool=real_pool.path, out=out)


def test_g1_passes_with_the_dataset_and_the_pool(g1_check, real_pool):
    r = g1_check
    assert r.ok, r.findings
    assert [f for f in r.findings if f.severity == "error"] == []
    assert set(r.hands) == {"left", "right"}
    assert len(r.episodes_read) == 20 and r.human_range_source == str(real_pool.path)
    lo, hi = r.human_tip_range
    assert 0.05 < lo < hi < 0.25
    for side, h in r.hands.items():
        # the Inspire hand at rest: fingers straight ahead (+x), the index side +z, the little -z
        tips = {f: np.asarray(p) for f, p in h.tips.items()}
        assert all(p[0] > 0.1 for p in tips.values()), (side, tips)
        assert tips["index"][2] > tips["middle"][2] > tips["ring"][2] > tips["little"][2]
        assert tips["thumb"][2] > tips["index"][2]
        assert 0.10 < h.wrist_to_row < 0.16
        assert all(0.15 < d < 0.25 for d in h.tip_distance.values())
        assert h.knuckles["middle"][1:] == pytest.approx([0, 0], abs=1e-4)  # x is its direction
        # every joint read from the dataset, inside its limits
        assert len(h.joints) == 13
        for row in h.joints:
            assert row.data_min is not None and row.outside == 0.0
            assert row.lower - 0.02 <= row.data_min <= row.data_max <= row.upper + 0.02


def test_g1_png_is_written(g1_check):
    png = Path(g1_check.png)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_human_range_of_the_bundled_pool_is_the_default(real_pool):
    # HUMAN_TIP_RANGE is documented as this measurement
    assert human_tip_range(real_pool) == pytest.approx(HUMAN_TIP_RANGE, abs=1e-3)


def test_cli_passes_and_prints_the_tables(capsys, small_g1, tmp_path):
    png = tmp_path / "g1.png"
    assert main(["robot", "check", "g1_inspire", "--dataset", str(small_g1), "--out",
                 str(png)]) == 0
    out = capsys.readouterr().out
    assert "tip thumb" in out and "L_pinky_proximal_joint" in out and "check passed" in out
    assert png.exists()
    assert main(["robot", "check", "g1_inspire", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["ok"] is True and d["hands"]["right"]["tips"]["index"][0] > 0.1


# -- failures, each with its reason -----------------------------------------------------------


def _codes(r, severity="error"):
    return {f.code for f in r.findings if f.severity == severity}


def test_knuckles_on_two_coincident_bodies_fail(tmp_path, capsys):
    # as on a gripper whose two jaws coincide at rest: index and little on one point
    toml = _variant(tmp_path, "jaws", 'little = { body = "L_pinky_proximal" }',
                    'little = { body = "L_index_proximal" }')
    r = check_embodiment(toml)
    assert not r.ok and _codes(r) == {"degenerate_frame"}
    (f,) = r.errors
    assert f.hand == "left" and "coincide" in f.message
    assert r.hands["left"].tips is None and r.hands["right"].tips is not None
    assert main(["robot", "check", str(toml)]) == 2
    assert "degenerate_frame" in capsys.readouterr().out
    assert main(["-q", "robot", "check", str(toml)]) == 2  # quiet: still the reason, on stderr
    got = capsys.readouterr()
    assert got.out == "" and "degenerate_frame" in got.err and "coincide" in got.err


def test_wrist_on_the_knuckle_row_fails(tmp_path):
    # LEAP's palm_lower mistake: a wrist body whose origin lies among the knuckles
    toml = _variant(tmp_path, "wrist", 'wrist = { body = "R_hand_base_link" }',
                    'wrist = { body = "R_index_proximal" }')
    r = check_embodiment(toml)
    assert not r.ok and _codes(r) == {"wrist_on_knuckle_row"}
    assert r.errors[0].hand == "right" and "cm from the knuckle row" in r.errors[0].message


def test_joint_index_beyond_the_feature_width_fails(tmp_path, small_g1, capsys):
    toml = _variant(tmp_path, "index",
                    '{ joint = "L_pinky_proximal_joint", feature = "observation.state", '
                    'index = 14,',
                    '{ joint = "L_pinky_proximal_joint", feature = "observation.state", '
                    'index = 40,')
    r = check_embodiment(toml, dataset=small_g1)
    assert not r.ok and _codes(r) == {"index_out_of_range"}
    msg = r.errors[0].message
    assert "L_pinky_proximal_joint" in msg and "observation.state[40]" in msg and "width 26" in msg
    assert main(["robot", "check", str(toml), "--dataset", str(small_g1)]) == 2
    assert "index_out_of_range" in capsys.readouterr().out


def test_joints_in_degrees_fail(tmp_path, small_g1):
    # the same dataset with the 14 arm joints stored in degrees
    root = tmp_path / "deg"
    shutil.copytree(small_g1, root)
    for f in (root / "data").rglob("*.parquet"):
        t = pq.read_table(f)
        for col in ("observation.state", "action"):
            a = np.stack(t.column(col).to_numpy(zero_copy_only=False)).astype(np.float32)
            a[:, :14] *= np.float32(180 / np.pi)
            arr = pa.array(list(a), type=t.schema.field(col).type)
            t = t.set_column(t.schema.get_field_index(col), col, arr)
        pq.write_table(t, f)
    r = check_embodiment("g1_inspire", dataset=root)
    assert not r.ok and _codes(r) == {"degrees"}
    assert {f.hand for f in r.errors} == {"left", "right"}
    assert {f.message.split("'")[1] for f in r.errors} == {"observation.state", "action"}
    assert "left_elbow_joint" in next(f.message for f in r.errors if f.hand == "left")
    assert "0.0174533" in r.errors[0].message
    # the hand joints (normalised, not angles) are untouched and stay inside their limits
    assert all(row.outside == 0.0 for h in r.hands.values() for row in h.joints[7:])


def test_a_missing_body_is_a_named_failure_not_a_traceback(tmp_path, capsys):
    toml = _variant(tmp_path, "missing", 'R_thumb_tip', 'R_thumb_tipp')
    r = check_embodiment(toml)
    assert not r.ok and _codes(r) == {"load"}
    assert "R_thumb_tipp" in r.errors[0].message and "R_thumb_tip" in r.errors[0].message
    assert main(["robot", "check", str(toml)]) == 2
    assert "load" in capsys.readouterr().out


# -- warnings --------------------------------------------------------------------------------


def test_values_outside_the_limits_warn(tmp_path, small_g1):
    # a sign error on one hand joint: 1.7 * v + 1.7 runs 1.7 .. 3.4 against limits 0 .. 1.7
    toml = _variant(tmp_path, "sign", 'index = 23, scale = -1.7', 'index = 23, scale = 1.7')
    r = check_embodiment(toml, dataset=small_g1)
    assert r.ok and _codes(r, "warn") == {"outside_limits"}
    # the measured column and the commanded one (robot_dims.action, paired with it)
    state, action = r.warnings
    assert "observation.state[23]" in state.message and "action[23]" in action.message
    for w in (state, action):
        assert w.hand == "right" and "R_index_proximal_joint" in w.message
        assert "units" in w.message and "robot import marks invalid" in w.message
    row = next(j for j in r.hands["right"].joints if j.joint == "R_index_proximal_joint")
    assert row.outside == 1.0 and row.data_min >= 1.7  # the table shows the measured column


def test_fingertips_far_from_the_human_range_warn(tmp_path):
    toml = _variant(tmp_path, "far", 'index = { body = "L_index_tip" }',
                    'index = { body = "L_index_tip", offset = [0.4, 0.0, 0.0] }')
    r = check_embodiment(toml)
    assert r.ok and "tip_distance" in _codes(r, "warn")
    w = next(f for f in r.warnings if f.code == "tip_distance")
    assert w.hand == "left" and "index" in w.message and r.hands["left"].tip_distance["index"] > 0.3


def test_aloha_passes_and_knuckles_on_its_jaws_fail(tmp_path):
    # the built-in gripper (a frame from the gripper link's axes) passes; the natural first try,
    # knuckles on the two jaw links, is refused by name instead of importing 0 % valid frames
    assert check_embodiment("aloha").ok
    dst = tmp_path / "aloha"
    shutil.copytree(BUILTIN_DIR / "aloha", dst)
    toml = dst / "aloha.toml"
    text = toml.read_text()
    frame = 'frame = { forward = "x", palm_normal = "-z" }'
    assert text.count(frame) == 2
    jaws = ('knuckles = { middle = { body = "vx300s_left/left_finger_link" }, '
            'index = { body = "vx300s_left/left_finger_link" }, '
            'little = { body = "vx300s_left/right_finger_link" } }')
    toml.write_text(text.replace(frame, jaws, 1))
    r = check_embodiment(toml)
    assert not r.ok and _codes(r) == {"degenerate_frame"}
    assert r.errors[0].hand == "left" and "coincide" in r.errors[0].message


def test_a_poses_embodiment_checks_its_columns_and_constant_knuckles(tmp_path, small_g1):
    text = ('name = "p"\nkinematics = "poses"\n[hands.right]\n'
            'wrist = { position = { feature = "observation.state", index = 0 }, '
            'rotation = { feature = "observation.state", index = 3, format = "rotvec" } }\n'
            'tips = { thumb = { feature = "observation.state", index = 6 }, '
            'index = { feature = "observation.state", index = 24 } }\n'
            'knuckles = { middle = [0.09, 0, 0], index = [0.085, 0, 0.02], little = KN }\n'
            '[robot_dims]\naction = { feature = "action", indices = [0] }\n'
            'state = { feature = "observation.state", indices = [0] }\n')
    toml = tmp_path / "poses.toml"
    toml.write_text(text.replace("KN", "[0.08, 0, -0.04]"))
    r = check_embodiment(toml, dataset=small_g1)
    assert _codes(r) == {"index_out_of_range"} and "no_model" in _codes(r, "warn")
    msg = r.errors[0].message
    assert "tips.index reads observation.state[26]" in msg and "width 26" in msg
    # constant knuckles that coincide fail at load: the check names it instead of raising
    toml.write_text(text.replace("KN", "[0.085, 0, 0.02]"))
    r = check_embodiment(toml, dataset=small_g1)
    assert _codes(r) == {"load"} and "coincide" in r.errors[0].message
