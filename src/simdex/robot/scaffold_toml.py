"""The embodiment TOML that ``simdex robot new`` writes: a :class:`~simdex.robot.scaffold.Scaffold`
as text, with a ``# TODO:`` comment on every choice the user must still make."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from simdex.layout import ROBOT_DIM
from simdex.robot.embodiment import Embodiment


def _q(s: str) -> str:
    return json.dumps(s)  # a TOML basic string, for plain names


def _rel(p: Path, out: str | Path | None) -> str:
    """``p`` as the TOML names it: relative to the TOML's folder, absolute if they share
    nothing but the root."""
    here = Path(out).resolve().parent if out else Path.cwd()
    if os.path.commonpath([here, p.resolve()]) == os.sep:
        return p.resolve().as_posix()
    return Path(os.path.relpath(p.resolve(), here)).as_posix()


def render(emb: Embodiment, raw: dict, res, action: str,
           out: str | Path | None) -> tuple[str, int]:
    """(TOML text, number of TODO comments) of a scaffold ``res``; ``emb``/``raw`` the model (and
    the TOML it came from, if any), ``action`` the dataset's commanded feature."""
    todo = 0

    def T(msg: str) -> str:
        nonlocal todo
        todo += 1
        return f"# TODO: {msg}"

    L = [f"# Embodiment scaffolded by `simdex robot new` from {Path(res.model).name}.",
         "# Check it with `simdex robot check THIS.toml --dataset DATASET --pool POOL --out "
         "check.png`;",
         "# the schema is in docs/robots.md.",
         f"name = {_q(str(raw.get('name', emb.model.stem)))}",
         'kinematics = "mujoco"', f"model = {_q(_rel(emb.model, out))}",
         f"base = {_q(str(raw.get('base', 'world')))}"]
    if not raw:
        L.append(T("base: the body whose frame is the body-centred frame (the robot's torso, or "
                   "world for a fixed mount)"))
    for a in emb.attach:
        L += ["", "[[attach]]", f"model = {_q(_rel(emb.path.parent / a.model, out))}",
              f"body = {_q(a.body)}", f"parent = {_q(a.parent)}",
              f"pos = {list(a.pos)}", f"quat = {list(a.quat)}"]
        if a.prefix:
            L.append(f"prefix = {_q(a.prefix)}")
    for s, h in res.hands.items():
        L += ["", f"[hands.{s}]", *_hand(h, T)]
    idx = sorted({i for h in res.hands.values() for _, _, i, _ in h.joints})[:ROBOT_DIM]
    if 0 < res.width <= ROBOT_DIM:  # the dataset's whole state vector (as a policy reads it)
        idx = list(range(res.width))
    feat = next((j[1] for h in res.hands.values() for j in h.joints), "observation.state")
    L += ["", "[robot_dims]",
          T("the robot dims: the commanded joints (action) and the same joints measured "
            "(state), at most 46"),
          f"action = {{ feature = {_q(action if res.feature else 'action')}, indices = {idx} }}",
          f"state = {{ feature = {_q(feat)}, indices = {idx} }}", ""]
    return "\n".join(L), todo


def _hand(h, T: Callable[[str], str]) -> list[str]:
    """The lines of one ``[hands.SIDE]`` table (``h`` a HandProposal)."""
    L = []
    if h.others:
        L.append(T(f"other candidate hands on this side: {', '.join(h.others)}"))
    L.append(T(f"side {h.side!r}: from the names; check it, and that the hand has all its "
               "fingers"))
    L.append(T(f"wrist: {h.wrist} (palm {h.palm}); the wrist is the body where the hand meets "
               "the arm, 8-10 cm behind the knuckles on a human hand"
               + (f"; {h.wrist_note}" if h.wrist_note else "")))
    L.append(f"wrist = {{ body = {_q(h.wrist)} }}")
    how = ("from the names in each chain" if h.fingers_from == "names" else
           "two jaws, named arbitrarily" if h.frame else
           "from the geometry: the thumb's tip stands apart, the others along the knuckle row "
           "from the thumb's side")
    L.append(T(f"which chain is which finger ({how}); a tip is each chain's leaf body: give "
               "offset = [x, y, z] (m, in its frame) if the fingertip pad lies beyond it"))
    L.append("tips = { " + ", ".join(f"{f} = {{ body = {_q(b)} }}" for f, b in h.tips.items())
             + " }")
    if h.frame:
        what = ("a two-finger hand: thumb is the jaw on the +z side (canonical), index the "
                "other" if len(h.tips) == 2 else
                f"{len(h.tips) - 1} fingers besides the thumb: no knuckle row (middle, index "
                "and little or ring)")
        L.append(T(f"{what}; the frame comes from the wrist body's axes: forward (toward the "
                   "fingers) and palm_normal, each one of x, y, z, -x, -y, -z"))
        L.append('frame = { forward = "x", palm_normal = "z" }')
    else:
        ring = "ring" in h.knuckles
        L.append(T("knuckles: each finger's first body; pick bodies on the finger centre lines "
                   "if these sit to one side"
                   + (" (ring stands in for the missing little finger)" if ring else "")))
        L.append("knuckles = { " + ", ".join(f"{k} = {{ body = {_q(b)} }}"
                                             for k, b in h.knuckles.items()) + " }")
    L.append(T("joints: joint = feature[index] * scale + offset, in radians (metres for "
               "slides); set scale and offset where the dataset uses other units or zeros "
               "(simdex robot check --dataset shows each joint's range beside its limits)"))
    if any(not name for *_, name in h.joints):
        L.append(T(f"no dataset names matched: the indices into {h.joints[0][1]!r} follow the "
                   "numbers in the joint names, else the model's order; set each to the "
                   "dataset's column"))
    L.append("joints = [")
    for j, feat, i, name in h.joints:
        note = f"  # {name}" if name else ""
        L.append(f"  {{ joint = {_q(j)}, feature = {_q(feat)}, index = {i} }},{note}")
    L.append("]")
    if h.unmapped:
        L.append(T("joints no dataset name matched (left at rest unless mapped): "
                   + ", ".join(f"{j}{h.hints.get(j, '')}" for j in h.unmapped)))
    if h.coupled:
        L.append("coupled = [")
        for j, src, mul, off in h.coupled:
            L.append(f"  {{ joint = {_q(j)}, source = {_q(src)}, multiplier = {mul:g}, "
                     f"offset = {off:g} }},")
        L.append("]")
    return L
