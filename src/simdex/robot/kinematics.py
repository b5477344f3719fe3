"""Robot forward kinematics with MuJoCo, and resampling to 30 Hz.

:class:`ForwardKinematics` compiles an embodiment's model once (URDFs through MuJoCo's compiler,
with ``<visual>``/``<collision>`` dropped and ``fusestatic="false"`` so meshes are not needed and
fixed-joint fingertip links survive; ``[[attach]]`` models mounted with ``MjSpec``), then per frame
sets ``qpos`` from the mapped dataset columns (``value * scale + offset``), applies the coupled
(mimic) joints itself (``mj_kinematics`` ignores equality constraints), runs ``mj_kinematics`` and
reads the wrist frames and fingertips in the ``base`` body's frame. The fixed native→canonical
matrices come from the model's own knuckles at the rest pose (:func:`rest_qpos`) through
:func:`simdex.representation.canonical_axes`.
"""

from __future__ import annotations

import logging
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from simdex.errors import InputError
from simdex.layout import FINGERS, FPS, HANDS
from simdex.representation import (
    axes_from_directions,
    canonical_axes,
    se3,
    se3_inverse,
    transform_points,
)
from simdex.robot.embodiment import Attachment, Embodiment, Ref, nearest

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Model loading.


DEFAULT_MASS = 1e-3
"""Mass (kg) given to a URDF link without an inertial (or with a zero one): MuJoCo rejects
massless moving bodies, forward kinematics ignores mass."""


def _strip_urdf(root: ET.Element) -> ET.Element:
    """Drop meshes and MuJoCo settings: forward kinematics needs neither. Links without mass get
    a small default inertial, else MuJoCo refuses the model ("mass and inertia of moving bodies
    must be larger than mjMINVAL")."""
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
        inertial = link.find("inertial")
        mass = inertial.find("mass") if inertial is not None else None
        try:
            massless = mass is None or float(mass.get("value", "0")) <= 0
        except ValueError:
            massless = True
        if massless:
            if inertial is not None:
                link.remove(inertial)
            inertial = ET.SubElement(link, "inertial")
            ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
            ET.SubElement(inertial, "mass", value=f"{DEFAULT_MASS:g}")
            i = f"{DEFAULT_MASS * 1e-4:g}"  # a 1 cm sphere's order of magnitude
            ET.SubElement(inertial, "inertia", ixx=i, iyy=i, izz=i, ixy="0", ixz="0", iyz="0")
    for m in root.findall("mujoco"):
        root.remove(m)
    return root


def model_names(model, kind: str) -> list[str]:
    """Every name of ``kind`` ("body", "joint", "site") in a compiled ``MjModel``."""
    import mujoco

    obj = {"body": mujoco.mjtObj.mjOBJ_BODY, "joint": mujoco.mjtObj.mjOBJ_JOINT,
           "site": mujoco.mjtObj.mjOBJ_SITE}[kind]
    count = {"body": model.nbody, "joint": model.njnt, "site": model.nsite}[kind]
    return [mujoco.mj_id2name(model, obj, i) or "" for i in range(count)]


def _parse_urdf(path: Path) -> ET.Element:
    try:
        return _strip_urdf(ET.parse(path).getroot())
    except (ET.ParseError, OSError) as e:
        raise InputError(str(path), f"model does not load: {e}") from e


def _merge_urdf(root: ET.Element, child: ET.Element, a: Attachment) -> None:
    """Mount the URDF ``child`` on link ``a.parent`` of ``root`` with a fixed joint."""
    from scipy.spatial.transform import Rotation

    def rename(e: ET.Element, attr: str = "name") -> None:
        e.set(attr, a.prefix + e.get(attr, ""))

    for e in child:
        if e.tag not in ("link", "joint"):
            continue
        if a.prefix:
            rename(e)
            for sub in ("parent", "child"):
                for s in e.findall(sub):
                    rename(s, "link")
            for s in e.findall("mimic"):
                rename(s, "joint")
        root.append(e)
    w, x, y, z = a.quat
    rpy = Rotation.from_quat([x, y, z, w]).as_euler("xyz")  # URDF rpy: R = Rz(y) Ry(p) Rx(r)
    j = ET.SubElement(root, "joint", name=f"{a.prefix}{a.body}_mount", type="fixed")
    ET.SubElement(j, "origin", xyz=" ".join(f"{float(v):.12g}" for v in a.pos),
                  rpy=" ".join(f"{float(v):.12g}" for v in rpy))
    ET.SubElement(j, "parent", link=a.parent)
    ET.SubElement(j, "child", link=a.prefix + a.body)


def _spec(emb: Embodiment):
    """An ``MjSpec`` of the main model with every attachment mounted.

    URDFs attached to a URDF are merged as XML (a fixed joint per mount), so names stay as in the
    files; MJCF models are attached with ``MjSpec`` frames (names get ``prefix``).
    """
    import mujoco

    urdf = emb.model.suffix.lower() == ".urdf"
    xml_att = [a for a in emb.attach if urdf and a.model.lower().endswith(".urdf")]
    spec_att = [a for a in emb.attach if a not in xml_att]
    try:
        if urdf:
            root = _parse_urdf(emb.model)
            links = {e.get("name") for e in root.iter("link")}
            for a in xml_att:
                if a.parent not in links:
                    raise InputError(str(emb.path), f"field attach: link {a.parent!r} is not in "
                                                    f"{emb.model.name}" + nearest(a.parent, links))
                _merge_urdf(root, _parse_urdf(emb.path.parent / a.model), a)
            # balanceinertia: some published URDFs (Allegro) carry inertias MuJoCo rejects
            # ("A + B >= C"); forward kinematics ignores them
            ET.SubElement(ET.SubElement(root, "mujoco"), "compiler", fusestatic="false",
                          discardvisual="true", balanceinertia="true")
            spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
        else:
            spec = mujoco.MjSpec.from_file(str(emb.model))
    except ValueError as e:
        raise InputError(str(emb.model), f"model does not load: {e}") from e
    children = []  # the attached specs must outlive the compile
    for a in spec_att:
        path = emb.path.parent / a.model
        try:
            child = (mujoco.MjSpec.from_string(ET.tostring(_parse_urdf(path), encoding="unicode"))
                     if path.suffix.lower() == ".urdf" else mujoco.MjSpec.from_file(str(path)))
        except ValueError as e:
            raise InputError(str(path), f"model does not load: {e}") from e
        children.append(child)
        parent, body = spec.body(a.parent), child.body(a.body)
        if parent is None or body is None:
            miss, sp, what = ((a.parent, spec, emb.model.name) if parent is None
                              else (a.body, child, a.model))
            raise InputError(str(emb.path), f"field attach: body {miss!r} is not in {what}"
                             + nearest(miss, [b.name for b in sp.bodies]))
        parent.add_frame(pos=list(a.pos), quat=list(a.quat)).attach_body(body, a.prefix, "")
    return spec, children


def compile_model(emb: Embodiment):
    """The embodiment's ``mujoco.MjModel`` (main model plus ``[[attach]]`` models).

    Raises
    ------
    InputError
        Naming the model file when it does not load or compile, or a body is missing.
    """
    spec, _children = _spec(emb)
    try:
        return spec.compile()
    except ValueError as e:
        raise InputError(str(emb.model), f"model does not compile: {e}") from e


# ---------------------------------------------------------------------------------------------
# Forward kinematics.


def rest_qpos(model) -> np.ndarray:
    """The rest pose (nq,): ``qpos0`` with each limited hinge or slide joint clamped into its
    range (a gripper's jaws at 0 would cross; every other joint keeps its ``qpos0``)."""
    q = model.qpos0.copy()
    for j in range(model.njnt):
        if model.jnt_limited[j] and int(model.jnt_type[j]) in (2, 3):  # slide, hinge
            a = int(model.jnt_qposadr[j])
            q[a] = np.clip(q[a], *model.jnt_range[j])
    return q


class ForwardKinematics:
    """Batched MuJoCo FK for one embodiment (``kinematics = "mujoco"``).

    Parameters
    ----------
    emb : Embodiment
    """

    def __init__(self, emb: Embodiment, check: bool = True):
        import mujoco

        self.emb = emb
        self.model = compile_model(emb)
        self.data = mujoco.MjData(self.model)
        self.base_id = self._body(emb.base, "base")
        self.hands = [emb.hands.get(s) for s in HANDS]
        self.joint_adr: list[np.ndarray] = []
        self.couple: list[tuple[int, int, float, float]] = []
        for hand in (h for h in self.hands if h is not None):
            for j in hand.joints:
                self._joint(j.joint, f"hands.{hand.side}.joints")
            for c in hand.coupled:
                self.couple.append((self._joint(c.joint, f"hands.{hand.side}.coupled"),
                                    self._joint(c.source, f"hands.{hand.side}.coupled"),
                                    c.multiplier, c.offset))
        self.frames_per_s = 0.0
        self.tip_mask = np.array([[h is not None and f in h.tips for f in FINGERS]
                                  for h in self.hands])  # (2, 5) bool
        self.refs = self._refs()  # resolved once; validates every name up front
        self.q_rest = rest_qpos(self.model)
        for hand in (h for h in self.hands if h is not None):
            for k, r in hand.knuckles.items():
                self._resolve(r, f"hands.{hand.side}.knuckles.{k}")
            if hand.frame and hand.frame.ref:
                self._resolve(hand.frame.ref, f"hands.{hand.side}.frame")
        self.findings = frame_findings(emb, self)  # the frame checks, at the rest pose
        if check:
            raise_findings(emb, self.findings)
        self.axes = self._rest_axes()  # (2, 3, 3)

    # -- name resolution ------------------------------------------------------------------
    def _body(self, name: str, field: str) -> int:
        import mujoco

        if name == "world":
            return 0
        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise InputError(str(self.emb.path), f"field {field}: body {name!r} is not in the "
                             f"model" + nearest(name, model_names(self.model, "body")))
        return i

    def _joint(self, name: str, field: str) -> int:
        import mujoco

        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise InputError(str(self.emb.path), f"field {field}: joint {name!r} is not in the "
                             f"model" + nearest(name, model_names(self.model, "joint")))
        if int(self.model.jnt_type[i]) not in (int(mujoco.mjtJoint.mjJNT_HINGE),
                                               int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise InputError(str(self.emb.path), f"field {field}: joint {name!r} is not a "
                                                 "hinge or slide joint")
        return int(self.model.jnt_qposadr[i])

    def _resolve(self, ref: Ref, field: str) -> tuple[bool, int, np.ndarray]:
        """(is_site, id, offset) of a body or site reference."""
        import mujoco

        if ref.kind == "site":
            i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, ref.name)
            if i < 0:
                raise InputError(str(self.emb.path), f"field {field}: site {ref.name!r} is not "
                                 "in the model" + nearest(ref.name, model_names(self.model, "site")
                                                          + model_names(self.model, "body")))
            return True, i, np.asarray(ref.offset)
        return False, self._body(ref.name, field), np.asarray(ref.offset)

    def _pose(self, ref: tuple[bool, int, np.ndarray]) -> np.ndarray:
        """World pose (4, 4) of a resolved body or site (with its offset) from the data."""
        is_site, i, off = ref
        d = self.data
        R = (d.site_xmat if is_site else d.xmat)[i].reshape(3, 3)
        o = (d.site_xpos if is_site else d.xpos)[i]
        return se3(R.copy(), o + R @ off)

    def _refs(self) -> list[tuple[int, int, tuple[bool, int, np.ndarray]]]:
        """(hand, slot, resolved ref) of every frame read per step: slot 0 wrist, 1..5 tips."""
        out = []
        for h, hand in enumerate(self.hands):
            if hand is None:
                continue
            out.append((h, 0, self._resolve(hand.wrist, f"hands.{hand.side}.wrist")))
            for k, f in enumerate(FINGERS):
                if f in hand.tips:
                    out.append((h, k + 1, self._resolve(hand.tips[f],
                                                         f"hands.{hand.side}.tips.{f}")))
        return out

    def rest_points(self, hand) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray],
                                         np.ndarray | None]:
        """Knuckles and fingertips of ``hand`` in its native wrist frame at the rest pose
        (:func:`rest_qpos`, couplings applied), metres, each (3,); and the ``frame`` body's
        rotation in the native wrist frame (3, 3), or None for a knuckle-defined frame."""
        import mujoco

        self.data.qpos[:] = self.q_rest
        self._apply_couplings()
        mujoco.mj_kinematics(self.model, self.data)
        Tw = self._pose(self._resolve(hand.wrist, "wrist"))
        Tw_inv = se3_inverse(Tw)

        def local(r: Ref, where: str) -> np.ndarray:
            return (Tw_inv @ self._pose(self._resolve(r, where))[:, 3])[:3]

        kn = {k: local(r, f"hands.{hand.side}.knuckles.{k}") for k, r in hand.knuckles.items()}
        tips = {f: local(r, f"hands.{hand.side}.tips.{f}") for f, r in hand.tips.items()}
        R = None
        if hand.frame is not None:
            ref = hand.frame.ref or hand.wrist
            R = Tw[:3, :3].T @ self._pose(self._resolve(ref, f"hands.{hand.side}.frame"))[:3, :3]
        return kn, tips, R

    def _rest_axes(self) -> np.ndarray:
        axes = np.tile(np.eye(3), (2, 1, 1))
        for h, hand in enumerate(self.hands):
            if hand is None:
                continue
            kn, _, R = self.rest_points(hand)
            axes[h] = hand_axes(hand, kn, R)
        return axes

    def _apply_couplings(self) -> None:
        q = self.data.qpos
        for dst, src, mul, off in self.couple:
            q[dst] = q[src] * mul + off

    # -- the batched loop -----------------------------------------------------------------
    def joint_values(self, columns: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Model joint values from dataset columns.

        Parameters
        ----------
        columns : feature name -> float64 array of shape (n, dim)

        Returns
        -------
        adr : int array (k,)       qpos addresses
        q : float64 array (n, k)   values (``value * scale + offset``)
        """
        adr, cols = [], []
        for hand in (h for h in self.hands if h is not None):
            for j in hand.joints:
                adr.append(self._joint(j.joint, "joints"))
                cols.append(columns[j.feature][:, j.index] * j.scale + j.offset)
        return np.array(adr, dtype=np.int64), np.stack(cols, axis=1)

    def run(self, adr: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """FK of every frame.

        Parameters
        ----------
        adr : int array (k,)        qpos addresses (from :meth:`joint_values`)
        q : float array (n, k)      joint values per frame

        Returns
        -------
        wrist : float64 array (n, 2, 4, 4)   native wrist poses in the base frame (identity for a
                                             missing hand)
        tips : float64 array (n, 2, 5, 3)    fingertips in the base frame (0 where missing)
        """
        import mujoco

        n = len(q)
        m, d = self.model, self.data
        # Bodies and sites read per frame: the base body first, then every wrist and tip.
        bodies = np.array([self.base_id] + [r[1] for _, _, r in self.refs if not r[0]], np.int64)
        sites = np.array([r[1] for _, _, r in self.refs if r[0]], np.int64)
        bpos, bmat = np.empty((n, len(bodies), 3)), np.empty((n, len(bodies), 9))
        spos, smat = np.empty((n, len(sites), 3)), np.empty((n, len(sites), 9))
        q0 = self.q_rest.copy()  # unmapped joints stay at rest
        t0 = time.perf_counter()
        for t in range(n):
            d.qpos[:] = q0
            d.qpos[adr] = q[t]
            self._apply_couplings()
            mujoco.mj_kinematics(m, d)
            bpos[t], bmat[t] = d.xpos[bodies], d.xmat[bodies]
            if len(sites):
                spos[t], smat[t] = d.site_xpos[sites], d.site_xmat[sites]
        dt = time.perf_counter() - t0
        self.frames_per_s = n / dt if dt > 0 else float("inf")
        log.debug("FK: %d frames in %.3f s (%.0f frames/s)", n, dt, self.frames_per_s)
        base = se3_inverse(se3(bmat[:, 0].reshape(n, 3, 3), bpos[:, 0]))
        poses = np.tile(np.eye(4), (n, 2, 6, 1, 1))
        kb, ks = 1, 0
        for h, slot, (is_site, _, off) in self.refs:
            if is_site:
                R, o, ks = smat[:, ks].reshape(n, 3, 3), spos[:, ks], ks + 1
            else:
                R, o, kb = bmat[:, kb].reshape(n, 3, 3), bpos[:, kb], kb + 1
            poses[:, h, slot] = base @ se3(R, o + R @ off)
        wrist = poses[:, :, 0]
        tips = poses[:, :, 1:, :3, 3] * self.tip_mask[None, :, :, None]
        return wrist, tips


# ---------------------------------------------------------------------------------------------
# The wrist-frame checks (run at load: a frame that cannot be built fails here, by name).

COINCIDENT_M = 0.005
"""Knuckles closer than this (metres) to each other define no direction."""
COLLINEAR_SIN = 0.2
"""The index-minus-little knuckle direction within ~11.5° of the wrist-to-middle direction
(|sin| below this) leaves the palm normal undetermined."""
THUMB_SIDE_M = 0.002
"""A two-finger hand's thumb jaw this far (metres) on the −z side of its index jaw at rest is on
the wrong side (closer calls are jaws at rest closed)."""
WRIST_TO_ROW_M = 0.04
"""A wrist closer than this (metres) to the knuckle row gives a short, arbitrary forward axis; a
human wrist sits 8-10 cm behind the knuckles."""


def _unit(axis: str) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(axis[-1])] = -1.0 if axis.startswith("-") else 1.0
    return v


def hand_axes(hand, knuckles: dict[str, np.ndarray], frame_rotation: np.ndarray | None
              ) -> np.ndarray:
    """The native-to-canonical matrix ``M`` (3, 3) of one hand: from its ``frame`` (the frame
    body's rotation ``frame_rotation`` (3, 3) in the native wrist frame) or its knuckles."""
    if hand.frame is not None:
        R = np.eye(3) if frame_rotation is None else frame_rotation
        return axes_from_directions(R @ _unit(hand.frame.forward),
                                    R @ _unit(hand.frame.palm_normal), hand.side)
    return canonical_axes(knuckles["middle"], knuckles["index"], knuckles[hand.side_knuckle],
                          hand.side)


def knuckle_problems(knuckles: dict[str, np.ndarray]) -> list[tuple[str, str]]:
    """Why knuckles cannot define a canonical wrist frame; empty when they can.

    Parameters
    ----------
    knuckles : "middle", "index" and "little" (or "ring") -> float array (3,) in the native
        wrist frame (metres), the wrist at the origin.

    Returns
    -------
    list of (code, message), code "degenerate_frame" (coincident or collinear knuckles) or
    "wrist_on_knuckle_row".
    """
    side = "little" if "little" in knuckles else "ring"
    m, i, li = (np.asarray(knuckles[k], np.float64) for k in ("middle", "index", side))
    pairs = [("index", side, i, li), ("middle", "index", m, i), ("middle", side, m, li)]
    for a, b, p, q in pairs:
        dist = float(np.linalg.norm(p - q))
        if dist < COINCIDENT_M:
            return [("degenerate_frame", f"knuckles {a} and {b} coincide at the rest pose "
                     f"({dist * 1000:.1f} mm apart), so they give no palm direction (on a gripper "
                     "do not put knuckles on the two jaws: give frame = { forward = ..., "
                     "palm_normal = ... } from the wrist body's axes, docs/robots.md)")]
    row = i - li
    to_row = float(np.linalg.norm(np.cross(i, row)) / np.linalg.norm(row))  # wrist to the row
    sin = float(np.linalg.norm(np.cross(m / np.linalg.norm(m), row / np.linalg.norm(row))))
    on_row = ("wrist_on_knuckle_row", f"the wrist is {min(to_row, np.linalg.norm(m)) * 100:.1f} "
              f"cm from the knuckle row (a human's is 8-10 cm; at least {WRIST_TO_ROW_M * 100:.0f}"
              " cm needed), so the forward axis is arbitrary: name as wrist the body where the "
              "hand meets the arm, or move it back with wrist.offset")
    # a wrist at the middle knuckle first: its direction is then noise, and so is the angle
    if np.linalg.norm(m) < WRIST_TO_ROW_M:
        return [on_row]
    if sin < COLLINEAR_SIN:
        return [("degenerate_frame", f"the knuckles are collinear with the wrist (index-to-{side} "
                 f"is {np.degrees(np.arcsin(min(sin, 1.0))):.1f}° from wrist-to-middle), so the "
                 "palm normal is undetermined: choose knuckles across the palm")]
    if to_row < WRIST_TO_ROW_M:
        return [on_row]
    return []


def _finding(side: str, code: str, message: str, severity: str = "error"):
    from simdex.robot.embodiment import FrameFinding

    return FrameFinding(severity, code, side, f"hands.{side}: {message}")


def frame_findings(emb: Embodiment, fk: ForwardKinematics) -> list:
    """The frame checks of every hand at the rest pose: list of
    :class:`simdex.robot.embodiment.FrameFinding`.

    Errors: ``degenerate_frame``, ``wrist_on_knuckle_row`` (knuckle frames). Warnings:
    ``tip_behind_wrist`` (a fingertip at canonical x <= 0), ``thumb_side`` (a two-finger hand
    whose thumb jaw lies on the −z side of its index jaw: swap them, or flip palm_normal).
    """
    out = []
    for hand in (h for h in fk.hands if h is not None):
        kn, tips, R = fk.rest_points(hand)
        if hand.frame is None:
            problems = knuckle_problems(kn)
            out += [_finding(hand.side, c, m) for c, m in problems]
            if problems:
                continue
        M = hand_axes(hand, kn, R)
        local = {f: M.T @ p for f, p in tips.items()}  # M is orthogonal: canonical = Mᵀ native
        behind = [f for f, p in local.items() if p[0] <= 0]
        if behind:
            out.append(_finding(hand.side, "tip_behind_wrist", f"tip(s) {', '.join(behind)} lie "
                                "behind the wrist (canonical x <= 0) at rest: check the wrist "
                                "body, the tips and, for a frame, its forward axis", "warn"))
        if set(local) == {"thumb", "index"}:
            gap = local["thumb"][2] - local["index"][2]
            if gap < -THUMB_SIDE_M:
                out.append(_finding(hand.side, "thumb_side", "the thumb jaw lies on the −z side "
                                    f"of the index jaw ({gap * 100:.1f} cm) at rest; the "
                                    "two-finger convention puts it on +z: swap thumb and index, "
                                    "or flip palm_normal", "warn"))
    return out


def raise_findings(emb: Embodiment, findings: list) -> None:
    """Raise :class:`simdex.robot.embodiment.EmbodimentError` on the first error finding."""
    from simdex.robot.embodiment import EmbodimentError

    for f in findings:
        if f.severity == "error":
            raise EmbodimentError(str(emb.path), f.message)


# ---------------------------------------------------------------------------------------------
# Poses from the dataset (kinematics = "poses").


def _rotations(x: np.ndarray, fmt: str) -> np.ndarray:
    if fmt == "quat_wxyz":
        return Rotation.from_quat(x[:, [1, 2, 3, 0]]).as_matrix()
    if fmt == "quat_xyzw":
        return Rotation.from_quat(x).as_matrix()
    if fmt == "rotvec":
        return Rotation.from_rotvec(x).as_matrix()
    return x.reshape(-1, 3, 3)


def poses_from_columns(emb: Embodiment, columns: dict[str, np.ndarray]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Wrists, fingertips and canonical axes straight from dataset features.

    Returns
    -------
    wrist : float64 (n, 2, 4, 4), tips : float64 (n, 2, 5, 3), axes : float64 (2, 3, 3),
    tip_mask : bool (2, 5)
    """
    from simdex.robot.embodiment import ROT_FORMATS

    n = len(next(iter(columns.values())))
    wrist = np.tile(np.eye(4), (n, 2, 1, 1))
    tips = np.zeros((n, 2, 5, 3))
    axes = np.tile(np.eye(3), (2, 1, 1))
    tip_mask = np.zeros((2, 5), dtype=bool)

    def vec(r: Ref, k: int = 3) -> np.ndarray:
        return columns[r.name][:, r.index:r.index + k]

    for h, side in enumerate(HANDS):
        hand = emb.hands.get(side)
        if hand is None:
            continue
        rot = hand.wrist_rotation
        R = _rotations(vec(rot, ROT_FORMATS[rot.format]), rot.format)
        wrist[:, h] = se3(R, vec(hand.wrist))
        for k, f in enumerate(FINGERS):
            if f in hand.tips:
                tips[:, h, k] = vec(hand.tips[f])
                tip_mask[h, k] = True
        inv = se3_inverse(wrist[:, h])
        kn = {}
        for name, r in hand.knuckles.items():
            kn[name] = (np.asarray(r.offset) if r.kind == "const"
                        else transform_points(inv, vec(r)[:, None])[:, 0].mean(axis=0))
        if hand.frame is None:
            raise_findings(emb, [_finding(side, c, m) for c, m in knuckle_problems(kn)])
        axes[h] = hand_axes(hand, kn, np.eye(3))
    return wrist, tips, axes, tip_mask


# ---------------------------------------------------------------------------------------------
# Resampling.


def resample_times(n: int, fps: float, where: str) -> np.ndarray:
    """Source-frame positions (float, (m,)) of the 30 Hz frames covering ``n`` frames at ``fps``.

    Raises
    ------
    InputError
        When ``fps`` is not a finite rate of at least 1 Hz.
    """
    if not np.isfinite(fps) or fps < 1.0:
        raise InputError(where, f"field fps: {fps!r} cannot be resampled to {FPS} Hz "
                                "(needs a finite rate of at least 1 Hz)")
    if fps == FPS or n < 2:
        return np.arange(n, dtype=np.float64)
    m = int(np.floor((n - 1) * FPS / fps + 1e-9)) + 1
    return np.arange(m) * (fps / FPS)


def resample_linear(x: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``x`` (n, ...) at fractional frame positions ``at`` (m,)."""
    if len(at) == len(x) and np.array_equal(at, np.arange(len(x))):
        return x
    i0 = np.clip(np.floor(at).astype(np.int64), 0, len(x) - 1)
    i1 = np.minimum(i0 + 1, len(x) - 1)
    w = (at - i0).reshape((-1,) + (1,) * (x.ndim - 1))
    return x[i0] * (1 - w) + x[i1] * w


def resample_poses(T: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Poses (n, 4, 4) at positions ``at``: translations interpolated, rotations slerped."""
    if len(at) == len(T) and np.array_equal(at, np.arange(len(T))):
        return T
    slerp = Slerp(np.arange(len(T), dtype=np.float64), Rotation.from_matrix(T[:, :3, :3]))
    return se3(slerp(np.clip(at, 0, len(T) - 1)).as_matrix(), resample_linear(T[:, :3, 3], at))
