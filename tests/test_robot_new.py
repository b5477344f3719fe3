"""``simdex robot new``: scaffolds of real models (LEAP, Allegro, G1 + Inspire, ALOHA) that load
and pass ``robot check``, with the tips a person would choose."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from simdex.cli import main
from simdex.robot.check import check_embodiment
from simdex.robot.embodiment import BUILTIN_DIR, Embodiment
from simdex.robot.scaffold import feature_names, match_names, scaffold_embodiment, words

REPO = Path(__file__).resolve().parents[1]
G1_DATA = REPO / "data" / "g1_inspire_pick_bottle"
LEAP = BUILTIN_DIR / "leap_bimanual"               # dex-urdf's LEAP URDFs, unchanged
ALOHA = BUILTIN_DIR / "aloha" / "aloha.xml"        # gym-aloha's bimanual MJCF
ALLEGRO = Path(__file__).parent / "data" / "allegro_hand"  # dex-urdf's, not built in


def _canonical_tips(toml: Path) -> dict:
    r = check_embodiment(toml)
    assert r.ok, r.findings
    return {s: {f: np.asarray(p) for f, p in h.tips.items()} for s, h in r.hands.items()}


@pytest.mark.parametrize("side", ["left", "right"])
def test_leap(tmp_path, side):
    out = tmp_path / f"leap_{side}.toml"
    s = scaffold_embodiment(LEAP / f"leap_hand_{side}.urdf", out=out)
    assert s.problems == [] and list(s.hands) == [side]
    h = s.hands[side]
    assert h.tips == {"thumb": "thumb_tip_head", "index": "index_tip_head",
                      "middle": "middle_tip_head", "ring": "ring_tip_head"}
    assert h.fingers_from == "names"
    # palm_lower sits on (right) or beyond (left) the knuckle row: the root "base" is proposed
    assert h.wrist == "base" and h.palm.startswith("palm_lower") and "fails" in h.wrist_note
    assert h.knuckles == {"middle": "mcp_joint_2", "index": "mcp_joint", "ring": "mcp_joint_3"}
    # LEAP's joints are named "0".."15" in motor order: the indices follow the names
    assert sorted((j, i) for j, _, i, _ in h.joints) == sorted((str(i), i) for i in range(16))
    text = out.read_text()
    assert text.count("# TODO:") == s.todos >= 6 and "wrist.offset" not in text
    emb = Embodiment.load(out)
    assert emb.model.resolve() == (LEAP / f"leap_hand_{side}.urdf").resolve()
    tips = _canonical_tips(out)[side]
    assert tips["index"][2] > tips["middle"][2] > tips["ring"][2]  # index side is +z
    assert all(tips[f][0] > 0.15 for f in ("index", "middle", "ring"))


@pytest.mark.parametrize("side,index_chain", [("right", "link_3.0_tip"),
                                              ("left", "link_11.0_tip")])
def test_allegro_fingers_from_the_geometry(tmp_path, side, index_chain):
    # Allegro's links are numbered: the fingers are told apart by where they stand
    out = tmp_path / "allegro.toml"
    s = scaffold_embodiment(ALLEGRO / f"allegro_hand_{side}.urdf", out=out)
    h = s.hands[side]
    assert h.fingers_from == "geometry" and s.problems == []
    assert h.tips["thumb"] == "link_15.0_tip" and h.tips["index"] == index_chain
    assert h.tips["middle"] == "link_7.0_tip" and h.wrist == "wrist"
    tips = _canonical_tips(out)[side]
    assert tips["thumb"][2] > tips["index"][2] > tips["middle"][2] > tips["ring"][2]
    assert [i for _, _, i, _ in h.joints] == list(range(16))


def test_g1_inspire_proposes_the_shipped_tips_and_maps_the_dataset(tmp_path):
    out = tmp_path / "g1.toml"
    s = scaffold_embodiment("g1_inspire", dataset=G1_DATA, out=out)
    shipped = tomllib.loads((BUILTIN_DIR / "g1_inspire" / "embodiment.toml").read_text())
    for side in ("left", "right"):
        want = shipped["hands"][side]
        h = s.hands[side]
        assert h.tips == {f: v["body"] for f, v in want["tips"].items()}
        assert h.knuckles == {k: v["body"] for k, v in want["knuckles"].items()}
        assert h.wrist == want["wrist"]["body"]
        assert any("3 fingers" in o for o in h.others)  # the G1's own hand, not chosen
        # every joint the names match is mapped to the shipped column; the thumbs' names
        # (ThumbBend, ThumbRotation) are left to the user, with both as hints
        shipped_idx = {j["joint"]: j["index"] for j in want["joints"]}
        assert len(h.joints) == 11
        assert all(shipped_idx[j] == i for j, _, i, _ in h.joints)
        assert len(h.unmapped) == 2 and all("Thumb" in v for v in h.hints.values())
        assert {c[0] for c in h.coupled} == {c["joint"] for c in want["coupled"]}
    assert s.width == 26 and len(s.mapped) == 22
    text = out.read_text()
    assert "# TODO: joints no dataset name matched" in text and "kLeftShoulderPitch" in text
    r = check_embodiment(out, dataset=G1_DATA)
    assert r.ok and r.errors == [], r.findings


def test_aloha_is_a_two_finger_hand_with_a_frame(tmp_path):
    # the names LeRobot's ALOHA datasets give their 14 values (info.json, no episodes needed)
    names = [f"{s}_{j}" for s in ("left", "right") for j in (
        "waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
    ds = tmp_path / "ds"
    (ds / "meta").mkdir(parents=True)
    feat = {"dtype": "float32", "shape": [14], "names": {"motors": names}}
    (ds / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": "v2.1", "fps": 50,
        "features": {"observation.state": feat, "action": feat}}))
    for f in ("episodes.jsonl", "tasks.jsonl"):
        (ds / "meta" / f).write_text("")
    out = tmp_path / "aloha.toml"
    s = scaffold_embodiment(ALOHA, dataset=ds, out=out)
    assert set(s.hands) == {"left", "right"} and s.problems == []
    for k, (side, h) in enumerate(s.hands.items()):
        assert h.frame and set(h.tips) == {"thumb", "index"} and h.knuckles == {}
        assert h.wrist == f"vx300s_{side}/gripper_link"
        # the six arm joints by name (the model's "vx300s_" prefix, common to all, ignored),
        # the wrist_rotate joint of the gripper link itself included
        assert [(j, i) for j, _, i, _ in h.joints] == [
            (f"vx300s_{side}/{n}", 7 * k + m) for m, n in enumerate(
                ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"))]
        # the jaws (slides in metres) are the user's to map, with the gripper value as a hint
        assert sorted(h.unmapped) == [f"vx300s_{side}/left_finger", f"vx300s_{side}/right_finger"]
        assert all(f"{side}_gripper" in v for v in h.hints.values())
    emb = Embodiment.load(out)
    assert emb.hands["left"].frame is not None


def test_names_are_matched_by_their_words():
    assert words("kLeftShoulderPitch") == ["left", "shoulder", "pitch"]
    assert words("L_pinky_proximal_joint") == ["left", "pinky", "proximal"]
    got = match_names(["kLeftElbow", "kRightElbow", "gripper"],
                      ["right_elbow_joint", "left_elbow_joint", "waist"])
    assert [(i, j) for i, j, _ in got] == [(0, "left_elbow_joint"), (1, "right_elbow_joint")]
    info = {"features": {"a": {"names": [["x", "y"]]}, "b": {"names": {"motors": ["m"]}},
                         "c": {"names": None}}}
    assert feature_names(info, "a") == ["x", "y"] and feature_names(info, "b") == ["m"]
    assert feature_names(info, "c") == []


def test_cli(tmp_path, capsys):
    out = tmp_path / "leap.toml"
    model = str(LEAP / "leap_hand_right.urdf")
    assert main(["robot", "new", model, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "wrist base" in printed and out.exists()
    assert "22 bodies, 16 joints" in printed and "thumb_temp_base" in printed  # the listing
    assert main(["robot", "new", model, "--out", str(out)]) == 2  # never over a file
    assert "exists" in capsys.readouterr().err
    assert main(["robot", "new", model, "--out", str(out), "--overwrite", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["hands"]["right"]["tips"]["thumb"] == "thumb_tip_head" and d["todos"] >= 6
    assert main(["robot", "check", str(out)]) == 0


def test_a_model_without_a_hand_is_refused(tmp_path, capsys):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text('<robot name="arm"><link name="a"/><link name="b"/>'
                    '<joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
                    '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/>'
                    '</joint></robot>')
    assert main(["robot", "new", str(urdf), "--out", str(tmp_path / "x.toml")]) == 2
    assert "no hand found" in capsys.readouterr().err
    assert not (tmp_path / "x.toml").exists()
