"""Embodiment files (TOML): how to get wrists, fingertips and robot dims out of a dataset.

The schema, with every field, the canonical-wrist-frame conventions (five-, four- and two-finger
hands, ``frame`` from a body's axes) and worked examples, is in ``docs/robots.md``; this module
parses and validates it (:meth:`Embodiment.load`) and holds the frame checks' entry point
(:func:`check_frame`). ``fps`` is not part of the file: it comes from the dataset.

Built-in embodiments live in ``simdex/embodiments/<name>/`` (``embodiment.toml`` or
``<name>.toml``) and are addressable by name: ``Embodiment.load("aloha")``.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from simdex.errors import InputError
from simdex.layout import FINGERS, HANDS, ROBOT_DIM

BUILTIN_DIR = Path(__file__).resolve().parent.parent / "embodiments"
KNUCKLES = ("middle", "index", "little")
"""Knuckle names; ``ring`` may stand in for ``little`` on a hand without one (LEAP, Allegro)."""
AXES = ("x", "y", "z", "-x", "-y", "-z", "+x", "+y", "+z")


class EmbodimentError(InputError):
    """An embodiment file is unusable (a name its model lacks, a degenerate wrist frame, ...).

    One line: ``<toml>: <field>: <reason>``. A subclass of :class:`InputError`, so the CLI exits
    with code 2."""
ROT_FORMATS = {"quat_wxyz": 4, "quat_xyzw": 4, "rotvec": 3, "matrix": 9}


@dataclass(frozen=True)
class FrameFinding:
    """One result of the wrist-frame checks (:func:`check_frame`): ``severity`` "error" (the
    embodiment cannot give meaningful fingertips; load fails) or "warn", a stable ``code``, the
    ``hand`` ("left"/"right") and a one-line ``message`` saying what to check."""

    severity: str
    code: str
    hand: str
    message: str


@dataclass(frozen=True)
class Ref:
    """A model element (``kind`` "body" or "site", ``name``) with an optional ``offset`` (3,)
    in its frame; or, in "poses" embodiments, a dataset column (``kind`` "feature", ``name`` =
    feature, ``index`` = first value) or a constant vector (``kind`` "const", ``offset``)."""

    kind: str
    name: str = ""
    index: int = 0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    format: str = ""


@dataclass(frozen=True)
class JointMap:
    """Model joint ``joint`` = ``feature[index] * scale + offset``."""

    joint: str
    feature: str
    index: int
    scale: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class Coupling:
    """Mimic joint: ``joint = source * multiplier + offset`` (applied after the mapped joints)."""

    joint: str
    source: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class Attachment:
    model: str
    body: str
    parent: str
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    prefix: str = ""


@dataclass(frozen=True)
class Frame:
    """A canonical wrist frame read off a body's (or site's) own axes instead of knuckles.

    ``forward`` (canonical x, wrist toward the fingertips) and ``palm_normal`` (canonical y, out
    of the palm) are signed axes of ``ref`` ("x", "-y", ...); ``ref`` None means the wrist's own
    axes. Canonical z follows from the hand's side (toward the thumb jaw of a gripper)."""

    forward: str
    palm_normal: str
    ref: Ref | None = None


@dataclass(frozen=True)
class Hand:
    side: str
    wrist: Ref
    wrist_rotation: Ref | None
    tips: dict[str, Ref]
    knuckles: dict[str, Ref]
    joints: tuple[JointMap, ...] = ()
    coupled: tuple[Coupling, ...] = ()
    frame: Frame | None = None

    @property
    def side_knuckle(self) -> str:
        """The knuckle on the far side from the index: ``little``, else ``ring``."""
        return "little" if "little" in self.knuckles else "ring"


@dataclass(frozen=True)
class Embodiment:
    """A parsed, validated embodiment file. Use :meth:`load`.

    Attributes
    ----------
    name, kinematics : str        kinematics is "mujoco" or "poses"
    path : Path                   the TOML file
    model : Path | None           main model file (mujoco)
    base : str                    body whose frame is the body-centred frame ("world" allowed)
    hands : dict                  "left"/"right" -> Hand; a missing hand is masked
    robot_feature : str           feature holding the robot-specific dims of the *target*: the
                                  commanded arm and hand joints (a dataset's ``action``)
    robot_indices : tuple of int  its columns, at most 46
    state_feature : str           feature holding the same joints as *measured* (the policy's
                                  input; a dataset's ``observation.state``)
    state_indices : tuple of int  its columns, as many as ``robot_indices``
    attach : tuple of Attachment
    """

    name: str
    kinematics: str
    path: Path
    model: Path | None
    base: str
    hands: dict[str, Hand]
    robot_feature: str
    robot_indices: tuple[int, ...]
    state_feature: str = ""
    state_indices: tuple[int, ...] = ()
    attach: tuple[Attachment, ...] = ()
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def load(cls, name_or_path: str | Path) -> Embodiment:
        """Load a built-in embodiment by name, or a TOML file (or a folder holding one).

        Raises
        ------
        InputError
            Naming the file and the field when the file is missing, not TOML, or invalid.
        """
        path = resolve(name_or_path)
        try:
            raw = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise InputError(str(path), f"unreadable embodiment file: {e}") from e
        return _parse(raw, path)

    def files(self) -> list[Path]:
        """The TOML file and every model file it uses (for checksums): the models, and for MJCF
        their ``<include>`` files and assets (meshes), which loading needs."""
        models = ([self.model] if self.model else []) + [self.path.parent / a.model
                                                         for a in self.attach]
        out = [self.path]
        for m in models:
            out += [m] + (_mjcf_files(m) if m.suffix.lower() == ".xml" else [])
        return list(dict.fromkeys(out))

    def checksum(self) -> str:
        """sha256 over the TOML and model files' bytes."""
        h = hashlib.sha256()
        for p in self.files():
            h.update(p.read_bytes())
        return h.hexdigest()

    def reads(self) -> list[tuple[str, str, int]]:
        """Every dataset column the embodiment reads: (what, feature, index), ``what`` naming
        the field (``hands.left.joints[3] (joint_name)``, ``robot_dims.action[0]``, ...)."""
        out = []
        for hand in self.hands.values():
            w = f"hands.{hand.side}"
            out += [(f"{w}.joints[{i}] ({j.joint})", j.feature, j.index)
                    for i, j in enumerate(hand.joints)]
            refs = [("wrist.position", hand.wrist), ("wrist.rotation", hand.wrist_rotation)]
            refs += [(f"tips.{f}", r) for f, r in hand.tips.items()]
            refs += [(f"knuckles.{k}", r) for k, r in hand.knuckles.items()]
            for name, r in refs:
                if r is not None and r.kind == "feature":
                    k = ROT_FORMATS.get(r.format, 3)
                    out.append((f"{w}.{name}", r.name, r.index + k - 1))
        out += [(f"robot_dims.action[{k}]", self.robot_feature, i)
                for k, i in enumerate(self.robot_indices)]
        out += [(f"robot_dims.state[{k}]", self.state_feature or self.robot_feature, i)
                for k, i in enumerate(self.state_indices or self.robot_indices)]
        return out

    def check_widths(self, widths: dict[str, int] | dict[str, dict], where: str) -> None:
        """Raise :class:`EmbodimentError` (one line, naming the dataset ``where``) when a
        feature the embodiment reads is narrower than an index read from it.

        ``widths``: feature -> values per frame, or ``info.json``'s ``features`` (feature ->
        ``{"dtype", "shape", ...}``; the width is the shape's product)."""
        widths = {k: v if isinstance(v, int) else int(np.prod(v.get("shape") or [1]))
                  for k, v in widths.items() if isinstance(v, int) or (
                      isinstance(v, dict) and v.get("dtype") not in ("video", "image", "string"))}
        for what, feat, i in self.reads():
            # a feature info.json does not declare is left to the per-episode read, which names
            # the episode lacking it
            if feat in widths and i >= widths[feat]:
                raise EmbodimentError(where, f"feature {feat!r} is {widths[feat]} wide; {what} "
                                             f"reads index {i} (embodiment {self.path})")

    def features(self) -> set[str]:
        """Every dataset feature the embodiment reads."""
        out = {self.robot_feature, self.state_feature or self.robot_feature}
        for hand in self.hands.values():
            out |= {j.feature for j in hand.joints}
            refs = [hand.wrist, hand.wrist_rotation, *hand.tips.values(), *hand.knuckles.values()]
            out |= {r.name for r in refs if r is not None and r.kind == "feature"}
        return out


def check_frame(emb: Embodiment, fk: Any = None) -> list[FrameFinding]:
    """The wrist-frame checks of every hand at the model's rest pose (``qpos0``).

    Errors (``degenerate_frame``: coincident or collinear knuckles; ``wrist_on_knuckle_row``:
    the wrist within a few cm of the knuckle row) make :class:`ForwardKinematics` (and so
    ``robot import``) fail at load with :class:`EmbodimentError`; this function only reports.
    Warnings: ``tip_behind_wrist``, ``thumb_side`` (two-finger convention).

    Parameters
    ----------
    emb : Embodiment
    fk : ForwardKinematics, optional
        Reused when given (built with ``check=False`` to inspect a broken embodiment).

    Returns
    -------
    list of FrameFinding; empty for a ``poses`` embodiment (constant knuckles are checked by
    :meth:`Embodiment.load`, knuckles from the data per episode on import).
    """
    from simdex.robot.kinematics import ForwardKinematics

    if emb.kinematics == "poses":  # constant knuckles were checked by load, data ones on import
        return []
    return list((fk or ForwardKinematics(emb, check=False)).findings)


def nearest(name: str, candidates, n: int = 3) -> str:
    """``" (nearest: 'a', 'b')"`` (difflib) for an error message, or "" when nothing is close."""
    import difflib

    near = difflib.get_close_matches(name, [c for c in candidates if c], n=n, cutoff=0.5)
    return f" (nearest: {', '.join(repr(c) for c in near)})" if near else ""


def _mjcf_files(model: Path) -> list[Path]:
    """The files an MJCF model reads besides itself: ``<include file>`` (recursively) and asset
    ``file`` attributes (relative to ``meshdir``/``assetdir`` where set), those that exist."""
    import xml.etree.ElementTree as ET

    out: list[Path] = []
    todo, seen = [model], {model}
    asset_dir = model.parent
    while todo:
        f = todo.pop(0)
        try:
            root = ET.parse(f).getroot()
        except (ET.ParseError, OSError):
            continue  # the loader names a broken file
        for c in root.iter("compiler"):
            d = c.get("meshdir") or c.get("assetdir")
            if d:
                asset_dir = model.parent / d
        for e in root.iter():
            file = e.get("file")
            if not file:
                continue
            p = (model.parent if e.tag == "include" else asset_dir) / file
            if e.tag == "include" and p not in seen:
                seen.add(p)
                todo.append(p)
            if p.is_file():
                out.append(p)
    return sorted(dict.fromkeys(out))


def builtin_names() -> list[str]:
    """Names of the embodiments shipped with simdex."""
    if not BUILTIN_DIR.is_dir():
        return []
    return sorted(p.name for p in BUILTIN_DIR.iterdir() if p.is_dir() and _toml_in(p))


def _toml_in(folder: Path) -> Path | None:
    for cand in (folder / "embodiment.toml", folder / f"{folder.name}.toml"):
        if cand.is_file():
            return cand
    found = sorted(folder.glob("*.toml"))
    return found[0] if len(found) == 1 else None


def resolve(name_or_path: str | Path) -> Path:
    """The TOML file meant by a built-in name, a file path or a folder path."""
    p = Path(name_or_path)
    if p.is_file():
        return p.resolve()
    if p.is_dir() and (t := _toml_in(p)):
        return t.resolve()
    if (BUILTIN_DIR / str(name_or_path)).is_dir() and (t := _toml_in(BUILTIN_DIR / str(p))):
        return t.resolve()
    raise InputError(str(name_or_path), "no such embodiment file, and not a built-in embodiment "
                                        f"(built-in: {', '.join(builtin_names()) or 'none'})")


# ---------------------------------------------------------------------------------------------
# Parsing.


def _get(d: dict, key: str, where: str, path: Path, types: type | tuple = object,
         default: Any = ...) -> Any:
    if key not in d:
        if default is ...:
            raise InputError(str(path), f"field {where}{key}: missing")
        return default
    v = d[key]
    if not isinstance(v, types) or isinstance(v, bool) and types in (int, float, (int, float)):
        raise InputError(str(path), f"field {where}{key}: {v!r} has the wrong type")
    return v


def _vec(v: Any, n: int, where: str, path: Path) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, int | float) for x in v):
        raise InputError(str(path), f"field {where}: expected {n} numbers, got {v!r}")
    return tuple(float(x) for x in v)


def _ref(v: Any, where: str, path: Path, poses: bool) -> Ref:
    if poses and isinstance(v, list):
        return Ref("const", offset=_vec(v, 3, where, path))  # type: ignore[arg-type]
    if not isinstance(v, dict):
        raise InputError(str(path), f"field {where}: expected a table, got {v!r}")
    off = _vec(v.get("offset", [0, 0, 0]), 3, where + ".offset", path)
    if poses:
        fmt = str(v.get("format", ""))
        if fmt and fmt not in ROT_FORMATS:
            raise InputError(str(path), f"field {where}.format: {fmt!r} is not one of "
                                        f"{', '.join(ROT_FORMATS)}")
        return Ref("feature", _get(v, "feature", where + ".", path, str),
                   _get(v, "index", where + ".", path, int, 0), off, fmt)  # type: ignore[arg-type]
    kinds = [k for k in ("body", "site") if k in v]
    if len(kinds) != 1:
        raise InputError(str(path), f"field {where}: give exactly one of body or site")
    return Ref(kinds[0], str(v[kinds[0]]), offset=off)  # type: ignore[arg-type]


def _hand(side: str, d: dict, path: Path, poses: bool) -> Hand:
    w = f"hands.{side}."
    wrist_d = _get(d, "wrist", w, path, dict)
    if poses:
        wrist = _ref(_get(wrist_d, "position", w + "wrist.", path, dict), w + "wrist.position",
                     path, True)
        rot = _ref(_get(wrist_d, "rotation", w + "wrist.", path, dict), w + "wrist.rotation",
                   path, True)
        rot = Ref(rot.kind, rot.name, rot.index, rot.offset, rot.format or "quat_wxyz")
    else:
        wrist, rot = _ref(wrist_d, w + "wrist", path, False), None
    tips_d = _get(d, "tips", w, path, dict)
    bad = sorted(set(tips_d) - set(FINGERS))
    if bad or not tips_d:
        raise InputError(str(path), f"field {w}tips: fingers must be among {FINGERS}, got "
                                    f"{sorted(tips_d)}")
    tips = {f: _ref(tips_d[f], f"{w}tips.{f}", path, poses) for f in FINGERS if f in tips_d}
    frame = _frame(d["frame"], w + "frame", path, poses) if "frame" in d else None
    kn_d = _get(d, "knuckles", w, path, dict, {} if frame else ...)
    if frame and kn_d:
        raise InputError(str(path), f"field {w}: give knuckles or frame, not both")
    bad = sorted(set(kn_d) - {"middle", "index", "ring", "little"})
    missing = [k for k in ("middle", "index") if k not in kn_d]
    if not ({"little", "ring"} & set(kn_d)):
        missing.append("little (or ring, on a hand without a little finger)")
    if not frame and (bad or missing):
        extra = f", unknown {bad}" if bad else ""
        raise InputError(str(path), f"field {w}knuckles: needs middle, index and little (or "
                                    f"ring); missing {missing}{extra}")
    knuckles = {k: _ref(kn_d[k], f"{w}knuckles.{k}", path, poses)
                for k in ("middle", "index", "ring", "little") if k in kn_d}
    joints, coupled = [], []
    for i, j in enumerate(_get(d, "joints", w, path, list, [])):
        wj = f"{w}joints[{i}]."
        joints.append(JointMap(_get(j, "joint", wj, path, str), _get(j, "feature", wj, path, str),
                               _get(j, "index", wj, path, int),
                               float(_get(j, "scale", wj, path, (int, float), 1.0)),
                               float(_get(j, "offset", wj, path, (int, float), 0.0))))
    for i, c in enumerate(_get(d, "coupled", w, path, list, [])):
        wc = f"{w}coupled[{i}]."
        coupled.append(Coupling(_get(c, "joint", wc, path, str), _get(c, "source", wc, path, str),
                                float(_get(c, "multiplier", wc, path, (int, float), 1.0)),
                                float(_get(c, "offset", wc, path, (int, float), 0.0))))
    if not poses and not joints:
        raise InputError(str(path), f"field {w}joints: a mujoco hand needs mapped joints")
    return Hand(side, wrist, rot, tips, knuckles, tuple(joints), tuple(coupled), frame)


def _axis(v: Any, where: str, path: Path) -> str:
    if v not in AXES:
        raise InputError(str(path), f"field {where}: {v!r} is not a signed axis (one of "
                                    "x, y, z, -x, -y, -z)")
    return v.lstrip("+")


def _frame(v: Any, where: str, path: Path, poses: bool) -> Frame:
    """``frame = { body|site = ..., forward = "x", palm_normal = "z" }``, checked."""
    if not isinstance(v, dict):
        raise InputError(str(path), f"field {where}: expected a table, got {v!r}")
    unknown = sorted(set(v) - {"body", "site", "forward", "palm_normal"})
    if unknown:
        raise InputError(str(path), f"field {where}: unknown keys {unknown} (expected body or "
                                    "site, forward, palm_normal)")
    fwd = _axis(_get(v, "forward", where + ".", path, str), where + ".forward", path)
    normal = _axis(_get(v, "palm_normal", where + ".", path, str), where + ".palm_normal", path)
    if fwd[-1] == normal[-1]:
        raise InputError(str(path), f"field {where}: forward {fwd!r} and palm_normal {normal!r} "
                                    "are the same axis; they must be perpendicular")
    kinds = [k for k in ("body", "site") if k in v]
    if len(kinds) > 1 or kinds and poses:
        raise InputError(str(path), f"field {where}: give at most one of body or site" +
                         (" (none in a poses embodiment: the wrist rotation's axes)" if poses
                          else ""))
    ref = Ref(kinds[0], str(v[kinds[0]])) if kinds else None
    return Frame(fwd, normal, ref)


def _attach(items: list, path: Path) -> tuple[Attachment, ...]:
    out = []
    for i, a in enumerate(items):
        w = f"attach[{i}]."
        if not isinstance(a, dict):
            raise InputError(str(path), f"field attach[{i}]: expected a table")
        model = _get(a, "model", w, path, str)
        if not (path.parent / model).is_file():
            raise InputError(str(path), f"field {w}model: {model} does not exist")
        out.append(Attachment(model, _get(a, "body", w, path, str), _get(a, "parent", w, path, str),
                              _vec(a.get("pos", [0, 0, 0]), 3, w + "pos", path),  # type: ignore
                              _vec(a.get("quat", [1, 0, 0, 0]), 4, w + "quat", path),  # type: ignore
                              str(a.get("prefix", ""))))
    return tuple(out)


def _parse(raw: dict, path: Path) -> Embodiment:
    kin = _get(raw, "kinematics", "", path, str)
    if kin not in ("mujoco", "poses"):
        raise InputError(str(path), f"field kinematics: {kin!r} is not 'mujoco' or 'poses'")
    poses = kin == "poses"
    model = None
    if not poses:
        model = path.parent / _get(raw, "model", "", path, str)
        if not model.is_file():
            raise InputError(str(path), f"field model: {model} does not exist")
    hands_d = _get(raw, "hands", "", path, dict)
    bad = sorted(set(hands_d) - set(HANDS))
    if bad or not hands_d:
        raise InputError(str(path), f"field hands: expected 'left' and/or 'right', got "
                                    f"{sorted(hands_d)}")
    hands = {s: _hand(s, hands_d[s], path, poses) for s in HANDS if s in hands_d}
    rd = _get(raw, "robot_dims", "", path, dict)
    if "action" in rd or "state" in rd:
        a_feat, a_idx = _dims(rd, "action", path)
        s_feat, s_idx = _dims(rd, "state", path)
        if len(a_idx) != len(s_idx):
            raise InputError(str(path), f"field robot_dims: {len(a_idx)} action and "
                                        f"{len(s_idx)} state indices; they name the same joints")
    else:  # the first schema: one source serves as target and input (states, not actions)
        a_feat, a_idx = _dims({"": rd}, "", path)
        s_feat, s_idx = a_feat, a_idx
        if str(path) not in _WARNED:  # once per file and process, however often it is loaded
            import logging

            _WARNED.add(str(path))
            logging.getLogger(__name__).warning(
                "%s: robot_dims names one source (%s) for both the target and the input; name "
                "the commanded joints as robot_dims.action and the measured ones as "
                "robot_dims.state", path, a_feat)
    if poses:  # constant knuckles fix the frame now: a degenerate one fails at load
        from simdex.robot.kinematics import knuckle_problems

        for hand in hands.values():
            if hand.frame is None and all(r.kind == "const" for r in hand.knuckles.values()):
                kn = {k: np.asarray(r.offset) for k, r in hand.knuckles.items()}
                for _, msg in knuckle_problems(kn):
                    raise EmbodimentError(str(path), f"hands.{hand.side}: {msg}")
    return Embodiment(
        name=str(raw.get("name", path.stem)), kinematics=kin, path=path, model=model,
        base=str(raw.get("base", "world")), hands=hands,
        robot_feature=a_feat, robot_indices=a_idx, state_feature=s_feat, state_indices=s_idx,
        attach=_attach(raw.get("attach", []), path), raw=raw)


_WARNED: set[str] = set()


def _dims(rd: dict, key: str, path: Path) -> tuple[str, tuple[int, ...]]:
    """(feature, indices) of ``robot_dims.<key>``, checked."""
    d = _get(rd, key, "robot_dims.", path, dict)
    where = f"robot_dims.{key}." if key else "robot_dims."
    indices = _get(d, "indices", where, path, list)
    if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in indices):
        raise InputError(str(path), f"field {where}indices: expected non-negative integers")
    if len(indices) > ROBOT_DIM:
        raise InputError(str(path), f"field {where}indices: {len(indices)} robot dims, at most "
                                    f"{ROBOT_DIM} fit the 88-D action")
    return _get(d, "feature", where, path, str), tuple(indices)
