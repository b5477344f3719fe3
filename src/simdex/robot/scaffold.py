"""``simdex robot new``: a first embodiment TOML from a URDF or MJCF model.

    >>> s = scaffold_embodiment("leap_hand_right.urdf", out="leap.toml")   # doctest: +SKIP
    >>> s.hands["right"].tips                                              # doctest: +SKIP

:func:`scaffold_embodiment` compiles the model with the loader the import uses
(:func:`simdex.robot.kinematics.compile_model`), then reads its kinematic tree:

- a *finger chain* is an unbranched run of bodies from a child of a *palm* down to a leaf, with at
  least one hinge or slide joint; a palm is a body with two or more finger chains. Each palm
  found is a hand (its side from ``left``/``right`` in the names, else the file name); where a
  side has several, the one with the most fingers is used and the others are named.
- the tip of a finger is its chain's leaf body, its knuckle the chain's first body.
- which chain is which finger: from the names in the chain (thumb, index, middle, ring, little,
  pinky), else from the geometry at rest (the thumb's tip stands farthest from the other tips;
  the others are ordered along the knuckle row from the thumb's side: index, middle, ring,
  little).
- the wrist: a body named like a wrist below the palm, the palm, then its ancestors; the first
  that passes the frame checks of :func:`simdex.robot.kinematics.knuckle_problems`.
- joints: every hinge or slide joint of the chains and of the palm's ancestors (the arm);
  URDF ``<mimic>`` joints become ``coupled``. With a dataset, ``info.json``'s feature names are
  matched to joint names by their words (``kLeftShoulderPitch`` ~ ``left_shoulder_pitch_joint``).

Whatever the user must still decide gets a ``# TODO:`` comment in the file.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from simdex.errors import SimdexError
from simdex.layout import FINGERS, HANDS
from simdex.robot.embodiment import Embodiment

MATCH_MIN = 0.5
"""Smallest word overlap (Jaccard) at which a dataset name is mapped to a joint."""
FINGER_WORDS = {"thumb": {"thumb", "th"}, "index": {"index", "ff", "first"},
                "middle": {"middle", "mf"}, "ring": {"ring", "rf"},
                "little": {"little", "pinky", "lf", "pinkie"}}
SIDE_WORDS = {"left": {"left", "l", "lh"}, "right": {"right", "r", "rh"}}
STOP_WORDS = {"k", "joint", "jnt", "link", "motor", "pos", "position", "q", "angle", "rad",
              "observation", "state", "action"}


@dataclass
class HandProposal:
    """One proposed hand: body names, and the joints (``joint``, ``feature``, ``index``,
    ``matched_name`` or "") in the order written."""

    side: str
    palm: str
    wrist: str
    tips: dict[str, str]
    knuckles: dict[str, str]
    fingers_from: str                  # "names" or "geometry"
    joints: list[tuple[str, str, int, str]] = field(default_factory=list)
    unmapped: list[str] = field(default_factory=list)
    coupled: list[tuple[str, str, float, float]] = field(default_factory=list)
    frame: bool = False                # a two-finger hand: frame from the wrist's axes
    wrist_note: str = ""
    others: list[str] = field(default_factory=list)   # other palms on this side
    hints: dict[str, str] = field(default_factory=dict)  # unmapped joint -> " (maybe ...)"


@dataclass
class Scaffold:
    """What :func:`scaffold_embodiment` found and wrote."""

    model: str
    out: str
    bodies: list[tuple[str, str]]                      # (body, parent)
    joints: list[tuple[str, str, str, list[float] | None]]  # (joint, body, kind, range)
    hands: dict[str, HandProposal]
    feature: str = ""
    width: int = 0                                     # values per frame of ``feature``
    mapped: list[tuple[str, str, int]] = field(default_factory=list)  # (dataset name, joint, i)
    todos: int = 0
    problems: list[str] = field(default_factory=list)  # check_frame errors of the written file
    text: str = field(default="", repr=False)

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# Names.


def words(name: str) -> list[str]:
    """Lower-case words of a name: split at case changes, digits and punctuation; the side
    prefixes ``L_``/``R_``/``lh_`` read as left/right; filler words (joint, link, ...) dropped."""
    s = re.sub(r"([a-z])([A-Z])", r"\1 \2", name)
    s = re.sub(r"([A-Z]+)([A-Z][a-z])", r"\1 \2", s)
    out = []
    for w in re.split(r"[^A-Za-z]+", s):
        w = w.lower()
        if not w or w in STOP_WORDS:
            continue
        for side, ws in SIDE_WORDS.items():
            if w in ws:
                w = side
        out.append(w)
    return out


def _finger_of(ws: set[str]) -> str | None:
    hits = [f for f, fw in FINGER_WORDS.items() if fw & ws]
    return hits[0] if len(hits) == 1 else None


def _side_of(ws: set[str]) -> str | None:
    hits = [s for s in HANDS if s in ws]
    return hits[0] if len(hits) == 1 else None


def _common(names: list[str]) -> set[str]:
    """Words every one of ``names`` holds (a model's prefix such as ``vx300s``), side words
    aside; they tell no two joints apart."""
    if len(names) < 2:
        return set()
    sets = [set(words(n)) for n in names]
    return set.intersection(*sets) - set(HANDS)


def _score(name: str, joint: str, drop: set[str] = frozenset()) -> float:  # type: ignore[assignment]
    """Jaccard overlap of two names' words (less ``drop``); 0 when their sides differ."""
    nw, w = set(words(name)) - drop, set(words(joint)) - drop
    if not nw or not w or (_side_of(nw) and _side_of(w) and _side_of(nw) != _side_of(w)):
        return 0.0
    return len(nw & w) / len(nw | w)


def match_names(names: list[str], joints: list[str]) -> list[tuple[int, str, float]]:
    """Dataset names matched one-to-one to joints by word overlap: (name index, joint, score)
    with score (Jaccard of the word sets, less the words all names or all joints share) at
    least :data:`MATCH_MIN`, best first."""
    drop = _common(names) | _common(joints)
    scored = [(s, -i, j) for i, n in enumerate(names) for j in joints
              if (s := _score(n, j, drop)) >= MATCH_MIN]
    out, used_n, used_j = [], set(), set()
    for s, mi, j in sorted(scored, key=lambda t: (-t[0], -t[1], t[2])):
        if -mi in used_n or j in used_j:
            continue
        used_n.add(-mi)
        used_j.add(j)
        out.append((-mi, j, s))
    return sorted(out)


def feature_names(info: dict, feature: str) -> list[str]:
    """The per-value names ``info.json`` gives a feature (a list, a nested list, or a dict of
    lists, as LeRobot writes them), or [] when it names none."""
    names = (info.get("features", {}).get(feature) or {}).get("names")
    if isinstance(names, dict):
        names = [n for v in names.values() if isinstance(v, list) for n in v]
    while isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):
        names = names[0]
    return [str(n) for n in names] if isinstance(names, list) else []


# ---------------------------------------------------------------------------------------------
# The tree.


class _Tree:
    """Names, parents, children, joints and rest positions of a compiled model's bodies."""

    def __init__(self, model):
        import mujoco

        from simdex.robot.kinematics import rest_qpos

        self.m = model
        self.n = model.nbody
        self.name = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
                     for b in range(self.n)]
        self.parent = [int(p) for p in model.body_parentid]
        self.children: list[list[int]] = [[] for _ in range(self.n)]
        for b in range(1, self.n):
            self.children[self.parent[b]].append(b)
        self.joints: list[list[str]] = [[] for _ in range(self.n)]
        self.joint_info = []
        for j in range(model.njnt):
            kind = {2: "slide", 3: "hinge"}.get(int(model.jnt_type[j]))
            jn = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
            rng = [float(v) for v in model.jnt_range[j]] if model.jnt_limited[j] else None
            self.joint_info.append((jn, self.name[int(model.jnt_bodyid[j])], kind or "free/ball",
                                    rng))
            if kind:
                self.joints[int(model.jnt_bodyid[j])].append(jn)
        data = mujoco.MjData(model)
        data.qpos[:] = rest_qpos(model)
        mujoco.mj_kinematics(model, data)
        self.xpos = data.xpos.copy()
        self.xmat = data.xmat.reshape(-1, 3, 3).copy()

    def chain(self, b: int) -> list[int] | None:
        """The unbranched run from ``b`` to a leaf, or None if it branches."""
        out = [b]
        while self.children[out[-1]]:
            if len(self.children[out[-1]]) > 1:
                return None
            out.append(self.children[out[-1]][0])
        return out

    def ancestors(self, b: int) -> list[int]:
        out = []
        while b != 0:
            b = self.parent[b]
            if b:
                out.append(b)
        return out

    def local(self, wrist: int, b: int) -> np.ndarray:
        """Rest position of body ``b`` in body ``wrist``'s frame."""
        return self.xmat[wrist].T @ (self.xpos[b] - self.xpos[wrist])


def _palms(t: _Tree) -> dict[int, list[list[int]]]:
    out = {}
    for b in range(1, t.n):
        chains = [c for c in (t.chain(k) for k in t.children[b])
                  if c is not None and any(t.joints[x] for x in c)]
        if len(chains) >= 2:
            out[b] = chains
    return out


def _name_fingers(t: _Tree, chains: list[list[int]]) -> tuple[dict[str, list[int]], str]:
    """finger -> chain, and "names" or "geometry"."""
    by_name = {}
    for c in chains:
        ws = {w for b in c for w in words(t.name[b])} | {w for b in c for j in t.joints[b]
                                                         for w in words(j)}
        f = _finger_of(ws)
        if f is None or f in by_name:
            by_name = None
            break
        by_name[f] = c
    if by_name:
        return by_name, "names"
    tip = np.array([t.xpos[c[-1]] for c in chains])
    d = np.linalg.norm(tip[:, None] - tip[None], axis=-1) + np.eye(len(chains)) * 1e9
    thumb = int(np.argmax(d.min(axis=1)))  # the tip standing farthest from the others
    rest = [k for k in range(len(chains)) if k != thumb]
    base = np.array([t.xpos[chains[k][0]] for k in rest])
    if len(rest) > 1:
        # along the knuckle row (the bases' principal axis), starting at the thumb's side
        centred = base - base.mean(axis=0)
        axis = np.linalg.svd(centred, full_matrices=False)[2][0]
        if (tip[thumb] - base.mean(axis=0)) @ axis < 0:
            axis = -axis
        rest = [rest[k] for k in np.argsort(-(centred @ axis), kind="stable")]
    out = {"thumb": chains[thumb]}
    for f, k in zip(FINGERS[1:], rest, strict=False):
        out[f] = chains[k]
    return out, "geometry"


def _pick_wrist(t: _Tree, palm: int, knuckles: dict[str, int],
                fingers: dict[str, list[int]]) -> tuple[int, str]:
    """The first wrist candidate whose frame passes the knuckle checks and lies behind the
    knuckles (the fingertips farther from it than the finger bases), and a note."""
    from simdex.robot.kinematics import knuckle_problems

    below = [b for b in range(1, t.n) if palm in t.ancestors(b) and not t.joints[b]
             and "wrist" in words(t.name[b])]
    cands = below + [palm] + [a for a in t.ancestors(palm)]
    first_problem = ""
    for w in cands:
        kn = {k: t.local(w, b) for k, b in knuckles.items()}
        problems = [m.split(",")[0] for _, m in knuckle_problems(kn)]
        reach = np.mean([np.linalg.norm(t.local(w, c[-1])) - np.linalg.norm(t.local(w, c[0]))
                         for c in fingers.values()])
        if reach < 0.02:
            problems.append(f"it lies beyond the knuckles: the tips reach only "
                            f"{reach * 100:.1f} cm farther from it than the finger bases")
        if not problems:
            note = "" if w == cands[0] else (
                f"{t.name[cands[0]]} fails the frame check ({first_problem}); "
                f"{t.name[w]} is the first body that passes")
            return w, note
        first_problem = first_problem or problems[0]
    return palm, f"no body passes the frame check ({first_problem}): give wrist.offset"


def _mimics(paths: list[tuple[Path, str]]) -> dict[str, tuple[str, float, float]]:
    """URDF ``<mimic>``: joint -> (source, multiplier, offset), with the attachment prefix."""
    out = {}
    for path, prefix in paths:
        if path.suffix.lower() != ".urdf":
            continue
        for j in ET.parse(path).getroot().iter("joint"):
            mm = j.find("mimic")
            if mm is not None:
                out[prefix + j.get("name", "")] = (prefix + mm.get("joint", ""),
                                                   float(mm.get("multiplier", 1)),
                                                   float(mm.get("offset", 0)))
    return out


# ---------------------------------------------------------------------------------------------
# The proposal.


def _numbers(joints: list[str]) -> dict[str, int] | None:
    """joint -> the one number in its name, when those numbers are exactly 0 .. n-1."""
    out = {}
    for j in joints:
        nums = re.findall(r"\d+(?:\.0+)?(?!\d)", j)
        if len(nums) != 1:
            return None
        out[j] = int(float(nums[0]))
    return out if sorted(out.values()) == list(range(len(joints))) else None


def _load(model: str | Path) -> tuple[Embodiment, dict]:
    """An Embodiment to compile: the TOML's own (model, attachments, base), or a bare model."""
    p = Path(model)
    if p.suffix.lower() in (".urdf", ".xml", ".mjcf"):
        if not p.is_file():
            raise SimdexError(f"{p}: no such model file")
        p = p.resolve()
        return Embodiment(p.stem, "mujoco", p, p, "world", {}, "", ()), {}
    emb = Embodiment.load(model)
    if emb.model is None:
        raise SimdexError(f"{emb.path}: kinematics = 'poses' has no model to scaffold from")
    return emb, emb.raw


def _side(t: _Tree, palm: int, chains: list[list[int]], file_words: set[str]) -> str | None:
    for bodies in ([palm], t.ancestors(palm), [b for c in chains for b in c]):
        ws = {w for b in bodies for w in words(t.name[b])}
        if s := _side_of(ws):
            return s
    return _side_of(file_words)


def _hands(t: _Tree, file_words: set[str]) -> dict[str, HandProposal]:
    palms = _palms(t)
    if not palms:
        raise SimdexError("no hand found: no body has two or more finger chains (unbranched "
                          "runs of bodies with a joint, ending in a leaf)")
    by_side: dict[str, list[int]] = {}
    unknown = []
    for p, chains in sorted(palms.items(), key=lambda kv: -len(kv[1])):
        s = _side(t, p, chains, file_words)
        (by_side.setdefault(s, []) if s else unknown).append(p)
    for s in HANDS:  # palms of no known side fill the sides still free
        if s not in by_side and unknown:
            by_side[s] = [unknown.pop(0)]
    out = {}
    for s in HANDS:
        if s not in by_side:
            continue
        palm, *others = by_side[s]
        fingers, how = _name_fingers(t, palms[palm])
        tips = {f: t.name[fingers[f][-1]] for f in FINGERS if f in fingers}
        two = len(fingers) == 2
        kn_ids = {}
        if not two:
            side_k = "little" if "little" in fingers else "ring"
            kn_ids = {k: fingers[k][0] for k in ("middle", "index", side_k) if k in fingers}
        if two or len(kn_ids) < 3:
            wrist, note, two = palm, "", True
        else:
            wrist, note = _pick_wrist(t, palm, kn_ids, fingers)
        out[s] = HandProposal(s, t.name[palm], t.name[wrist], tips,
                              {k: t.name[b] for k, b in kn_ids.items()} if not two else {},
                              how, frame=two, wrist_note=note,
                              others=[f"{t.name[o]} ({len(palms[o])} fingers)" for o in others])
    return out


def _hand_joints(t: _Tree, hands: dict[str, HandProposal]) -> dict[str, list[str]]:
    """Per hand its arm joints (root to palm) and finger joints, minus joints both hands share
    (a torso) and mimic joints (handled by the caller)."""
    ids = {t.name[b]: b for b in range(t.n)}
    per = {}
    for s, h in hands.items():
        palm = ids[h.palm]
        arm = [*reversed(t.ancestors(palm)), palm]  # the palm's own joint too (ALOHA's wrist)
        fingers = [b for b in range(1, t.n) if palm in t.ancestors(b)]
        per[s] = [j for b in arm + fingers for j in t.joints[b]]
    if len(per) == 2:
        shared = set(per["left"]) & set(per["right"])
        per = {s: [j for j in js if j not in shared] for s, js in per.items()}
    return per


def scaffold_embodiment(model: str | Path, dataset: str | Path | None = None,
                        out: str | Path | None = None, overwrite: bool = False) -> Scaffold:
    """Propose an embodiment for a model and write it as TOML.

    Parameters
    ----------
    model : URDF or MJCF file, or an embodiment (TOML, folder or built-in name) whose model and
        ``[[attach]]`` models to start from
    dataset : LeRobot dataset root whose ``info.json`` feature names are matched to joints
    out : TOML to write (refused if it exists, unless ``overwrite``); None writes nothing
    overwrite : replace ``out``

    Returns
    -------
    Scaffold
        ``problems`` lists the frame-check errors of the written file (each also a TODO).
    """
    from simdex.robot.kinematics import compile_model
    from simdex.robot.scaffold_toml import render

    emb, raw = _load(model)
    if out is not None and Path(out).exists() and not overwrite:
        raise SimdexError(f"{out}: exists (give --overwrite to replace it)")
    t = _Tree(compile_model(emb))
    hands = _hands(t, set(words(emb.model.stem)))
    mimic = _mimics([(emb.model, "")] + [(emb.path.parent / a.model, a.prefix)
                                          for a in emb.attach])
    feature, names, action, width = _dataset_names(dataset)
    res = Scaffold(str(emb.model), str(out or ""),
                   [(t.name[b], t.name[t.parent[b]]) for b in range(1, t.n)], t.joint_info,
                   hands, feature if dataset is not None else "", width)
    res.mapped = _map_joints(hands, _hand_joints(t, hands), mimic, names, feature)
    res.text, res.todos = render(emb, raw, res, action, out)
    if out is not None:
        from simdex.io import atomic_write_bytes

        Path(out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out, res.text.encode())
        res.problems = _verify(Path(out))
    return res


def _dataset_names(dataset: str | Path | None) -> tuple[str, list[str], str, int]:
    """(feature, its per-value names, the action feature, its width) of a dataset's
    ``info.json``: ``observation.state`` when it names its values, else the first feature that
    does; without a dataset ("observation.state", [], "action", 0)."""
    if dataset is None:
        return "observation.state", [], "action", 0
    from simdex.sources.lerobot import LeRobotDataset

    info = LeRobotDataset.open(dataset).info
    feats = info.get("features", {})
    named = [f for f in feats if feature_names(info, f)]
    feature = "observation.state" if "observation.state" in named else (
        named or ["observation.state"])[0]
    shape = feats.get(feature, {}).get("shape")
    action = "action" if feats.get("action", {}).get("shape") == shape else feature
    width = int(np.prod(shape)) if isinstance(shape, list) else 0
    return feature, feature_names(info, feature), action, width


def _map_joints(hands: dict[str, HandProposal], per: dict[str, list[str]],
                mimic: dict[str, tuple[str, float, float]], names: list[str],
                feature: str) -> list[tuple[str, str, int]]:
    """Fill each hand's joints (matched to ``names``, else numbered), unmapped joints with
    hints, and coupled joints; return the (name, joint, index) matches."""
    free_all = [j for js in per.values() for j in js if j not in mimic]
    matched = {j: (i, names[i]) for i, j, _ in match_names(names, free_all)}
    k = 0
    for s, h in hands.items():
        free = [j for j in per[s] if j not in mimic]
        h.coupled = [(j, *mimic[j]) for j in per[s] if j in mimic]
        if any(j in matched for j in free):
            h.joints = [(j, feature, matched[j][0], matched[j][1]) for j in free if j in matched]
            h.unmapped = [j for j in free if j not in matched]
        else:  # nothing named: by the numbers in the joint names (LEAP's "0"-"15"), else
            # in model order; to be checked either way
            nums = _numbers(free)
            h.joints = [(j, feature, nums[j] if nums else k + n, "") for n, j in enumerate(free)]
            k += len(free)
    taken = {i for h in hands.values() for _, _, i, n in h.joints if n}
    drop = _common(names) | _common(free_all)
    for h in hands.values():  # the closest names still free, below the matching threshold
        for j in h.unmapped:
            sc = {i: _score(names[i], j, drop) for i in range(len(names)) if i not in taken}
            top = max(sc.values(), default=0.0)
            if top > 0:
                h.hints[j] = " (maybe " + " or ".join(f"{names[i]} [{i}]" for i, v in sc.items()
                                                      if v == top) + "?)"
    return [(name, j, i) for h in hands.values() for j, _, i, name in h.joints if name]


def _verify(path: Path) -> list[str]:
    """Errors of the written file at load and in the frame checks (empty: it loads)."""
    from simdex.robot.embodiment import check_frame

    try:
        emb = Embodiment.load(path)
        return [f.message for f in check_frame(emb) if f.severity == "error"]
    except SimdexError as e:
        return [str(e)]
