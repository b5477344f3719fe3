"""Retargeting human motion onto any embodiment: arms and hands by whole-chain IK.

:class:`simdex.synth.robot.RobotRetargeter` copies the wrist pose into a floating hand's six
mount joints. An arm cannot take a copied pose, so :class:`ChainRetargeter` makes the human
wrist pose a *target* of the arm (:class:`simdex.robot.chain_ik.ChainIK`) and the fingertips
targets of the hand, in the wrist frame the arm reached.

**Workspace mapping.** The human wrist position ``o`` (EgoDex body frame: x left, y up,
z forward) is moved into the reach of the robot arm driving that hand::

    p = c_robot + s_arm · F · BODY_TO_BASE · (o − c_human)

- ``c_human`` (:data:`HUMAN_WRIST_CENTER`): the human's typical wrist position per hand, a
  constant, so that episodes keep their positions relative to each other;
- ``c_robot``: the arm's root (the body of its first joint) plus :attr:`ArmConfig.reach_fraction`
  of the way to the wrist at the rest pose, so the arm works around a bent elbow, away from
  full stretch and from its own base (ALOHA's two grippers, 8 cm apart at rest, are then 34 cm
  apart, as human wrists are). 0.7 by measurement on the twelve synthetic skills: the arms of
  ALOHA and G1 reach 95 % of the wrist targets to 0.5 mm (0.6: 2.5 mm on ALOHA; 0.8: 15 mm on
  G1, stretched);
- ``s_arm`` = the arm's reach / :data:`HUMAN_ARM_REACH`, clipped to
  :attr:`ArmConfig.scale_range` (at most 1): a shorter arm makes smaller motions (G1: 0.75), a
  longer one the human's own (ALOHA); the reach is the largest root-to-wrist distance over
  configurations sampled within the joint limits (seeded);
- ``F``: which way the robot faces. For two arms, the base frame's "left" is the direction from
  the right arm's root to the left's (horizontal, z up), forward ``left × up``; ALOHA's arms
  face each other along x, so its operator looks along +y. One arm: the base body's axes.

A hand whose wrist a slide joint moves (a floating mount, such as ``leap_bimanual``'s) has no
workspace to map into: its wrist goes where the human's is, ``F · BODY_TO_BASE · o`` lifted by
``RetargetConfig.base_offset``, as :class:`simdex.synth.robot.RobotRetargeter` places it.

The wrist *orientation* is the human's, through the robot's canonical axes (``C Mᵀ``, as in
:mod:`simdex.synth.robot`), turned by ``F``. Fingertips in the human canonical wrist frame are
scaled by robot hand size / :data:`~simdex.synth.robot.HUMAN_HAND_LENGTH` (the robot's: its
farthest fingertip from the wrist at rest) and given to the IK in the native wrist frame.
Targets an arm cannot reach (or a gripper's one opening cannot match) are approached as
closely as damped least squares gets; the residuals are reported.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from simdex.errors import SimdexError
from simdex.layout import FINGERS, HANDS, tips_slice
from simdex.robot.chain_ik import ChainIK, ChainIKConfig
from simdex.store import LEFT, RIGHT, EpisodeRecord
from simdex.synth.robot import (
    BODY_TO_BASE,
    RetargetConfig,
    RobotEpisode,
    _bridge,
    _bridge_rot,
)

log = logging.getLogger(__name__)

HUMAN_WRIST_CENTER = {"left": (0.17, 0.40, 0.36), "right": (-0.17, 0.40, 0.36)}
"""m, EgoDex body frame: the median wrist position of each hand over the bundled real EgoDex
episodes (the synthetic skills' wrists sit within 3 cm of it)."""
HUMAN_ARM_REACH = 0.6
"""m: shoulder to wrist of an outstretched adult arm."""


@dataclass(frozen=True)
class ArmConfig:
    """How human wrists map into a robot arm's workspace (module docstring).

    Attributes
    ----------
    reach_fraction : float        where ``c_robot`` sits from the arm's root to its rest wrist
    scale_range : (lo, hi)        bounds of ``s_arm``
    samples : int                 configurations sampled for the reach
    ik : ChainIKConfig
    """

    reach_fraction: float = 0.7
    scale_range: tuple[float, float] = (0.3, 1.0)
    samples: int = 512
    ik: ChainIKConfig = field(default_factory=ChainIKConfig)


class ChainRetargeter:
    """Human :class:`EpisodeRecord` → the state feature of any ``mujoco`` embodiment.

    Parameters
    ----------
    embodiment : built-in name, TOML path or :class:`simdex.robot.embodiment.Embodiment`
    config : RetargetConfig, optional     (its ``human_hand_length``)
    arm : ArmConfig, optional
    """

    def __init__(self, embodiment, config: RetargetConfig | None = None,
                 arm: ArmConfig | None = None):
        from simdex.robot.embodiment import Embodiment
        from simdex.robot.kinematics import ForwardKinematics

        self.config = config or RetargetConfig()
        self.arm = arm or ArmConfig()
        self.emb = (embodiment if isinstance(embodiment, Embodiment)
                    else Embodiment.load(embodiment))
        if self.emb.kinematics != "mujoco":
            raise SimdexError(f"{self.emb.path}: synth robot needs kinematics = \"mujoco\"")
        fk = ForwardKinematics(self.emb)
        self.model, self.axes = fk.model, fk.axes
        feats = {j.feature for h in self.emb.hands.values() for j in h.joints}
        if len(feats) != 1:
            raise SimdexError(f"{self.emb.path}: retargeting writes one state feature; the "
                              f"joints map to {sorted(feats)}")
        self.state_feature = feats.pop()
        self.ik = ChainIK(fk, self.state_feature, self.arm.ik)
        self.sides = [s for s in HANDS if s in self.emb.hands]
        width = 1 + max(self.ik.indices)
        self.state_names = [f"unused_{i}" for i in range(width)]
        for hand in self.emb.hands.values():
            for j in reversed(hand.joints):  # the first joint reading a column names it
                self.state_names[j.index] = j.joint
        self.rest_v = self.ik.rest()
        self.rest_tips = self.ik.local_tips(self.rest_v)          # (2, 5, 3)
        self.rest_wrist = self.ik.wrist_poses()                    # (2, 4, 4)
        reach = np.nanmax(np.linalg.norm(self.rest_tips, axis=-1), axis=-1)
        self.scale = float(np.nanmax(reach) / self.config.human_hand_length)
        self.roots = self._roots()
        self.facing = self._facing()
        self.arm_scale = self._arm_scales()
        self.centers = {h: self.roots[h] + self.arm.reach_fraction
                        * (self.rest_wrist[h, :3, 3] - self.roots[h]) for h in range(2)}
        if self._floating():  # slides place the hand anywhere: the human's own positions
            self.arm_scale = np.ones(2)
            off = np.asarray(self.config.base_offset, np.float64)
            self.centers = {h: self.facing @ BODY_TO_BASE @ np.asarray(
                HUMAN_WRIST_CENTER[HANDS[h]]) + off for h in range(2)}

    # -- the workspace --------------------------------------------------------------------
    def _roots(self) -> np.ndarray:
        """(2, 3) world position of each arm's root: the body of the topmost joint moving the
        wrist (the wrist itself for a hand without an arm)."""
        import mujoco

        m, d = self.model, self.ik.data
        self.ik._set(self.rest_v)
        out = self.rest_wrist[:, :3, 3].copy()
        for h, (body, _, ref) in enumerate(self.ik.wrists):
            if ref is None:
                continue
            depth = {}
            for k in self.ik.arm_vars:
                for jid, _, _ in self.ik.drives[k]:
                    b, n = int(m.jnt_bodyid[jid]), 0
                    a = body
                    while a > 0 and a != b:
                        a, n = int(m.body_parentid[a]), n + 1
                    if a == b:
                        depth[b] = n
            if depth:
                out[h] = d.xpos[max(depth, key=depth.get)]
        mujoco.mj_kinematics(m, d)
        return out

    def _floating(self) -> bool:
        """Whether a slide joint moves a wrist (a floating mount, not an arm)."""
        import mujoco

        m = self.model
        return any(int(m.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE)
                   for k in self.ik.arm_vars for jid, _, _ in self.ik.drives[k])

    def _facing(self) -> np.ndarray:
        """F (3, 3): base-frame axes (forward, left, up) of the robot in the world."""
        present = [h for h in range(2) if self.ik.wrists[h][2] is not None]
        if len(present) == 2:
            left = self.roots[0] - self.roots[1]
            left[2] = 0.0
            if np.linalg.norm(left) > 1e-6:
                left /= np.linalg.norm(left)
                up = np.array([0.0, 0.0, 1.0])
                return np.stack([np.cross(left, up), left, up], axis=1)
        base = self.fk_base()
        return base

    def fk_base(self) -> np.ndarray:
        """The base body's world rotation (3, 3) at rest."""
        import mujoco

        b = 0 if self.emb.base == "world" else mujoco.mj_name2id(
            self.model, mujoco.mjtObj.mjOBJ_BODY, self.emb.base)
        self.ik._set(self.rest_v)
        return self.ik.data.xmat[b].reshape(3, 3).copy()

    def _arm_scales(self) -> np.ndarray:
        """(2,) s_arm: sampled reach of each arm over :data:`HUMAN_ARM_REACH`."""
        rng = np.random.default_rng(0)
        lo = np.where(np.isfinite(self.ik.lo), self.ik.lo, -np.pi)
        hi = np.where(np.isfinite(self.ik.hi), self.ik.hi, np.pi)
        reach = np.zeros(2)
        for _ in range(self.arm.samples):
            v = self.rest_v.copy()
            a = self.ik.arm_vars
            v[a] = rng.uniform(lo[a], hi[a])
            self.ik._set(v)
            T = self.ik.wrist_poses()
            reach = np.maximum(reach, np.linalg.norm(T[:, :3, 3] - self.roots, axis=1))
        self.ik._set(self.rest_v)
        out = np.clip(reach / HUMAN_ARM_REACH, *self.arm.scale_range)
        no_arm = np.array([not len(self.ik.arm_vars)] * 2)
        return np.where(no_arm, 1.0, out)

    def body_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """The human body frame placed rigidly in the world, ``(R (3, 3), offset (3,))``, for
        the head camera of ``--video``: the rotation of the mapping, and the offset that puts
        the operator's eyes (:data:`simdex.synth.robot_video.HEAD`) where the mapping of each
        hand would put them, averaged over the hands."""
        from simdex.synth.robot_video import HEAD

        R = self.facing @ BODY_TO_BASE
        eyes = [self.centers[h] + self.arm_scale[h] * R @ (HEAD - np.asarray(
            HUMAN_WRIST_CENTER[HANDS[h]])) for h in range(2) if self.ik.wrists[h][2] is not None]
        return R, np.mean(eyes, axis=0) - R @ HEAD

    # -- one episode ----------------------------------------------------------------------
    def _targets(self, rec: EpisodeRecord, h: int, ok: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """World wrist targets (n, 4, 4) and native-frame fingertip targets (n, 5, 3) of hand
        ``h``, bridged over invalid frames (the rest pose when never valid)."""
        n = rec.n_frames
        if not ok.any() or self.ik.wrists[h][2] is None:
            return (np.repeat(self.rest_wrist[h][None], n, axis=0),
                    np.repeat(self.rest_tips[h][None], n, axis=0))
        C = rec.wrist[:, h, :, :3].astype(np.float64)
        o = rec.wrist[:, h, :, 3].astype(np.float64)
        M = self.axes[h]
        R = _bridge_rot(C @ M.T, ok)
        o = _bridge(o, ok)
        p = rec.action[:, tips_slice(h)].astype(np.float64).reshape(n, 5, 3)
        tips = _bridge(np.einsum("ij,nkj->nki", M, p) * self.scale, ok)
        F = self.facing @ BODY_TO_BASE
        c_h = np.asarray(HUMAN_WRIST_CENTER[HANDS[h]])
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = F @ R
        T[:, :3, 3] = self.centers[h] + self.arm_scale[h] * (o - c_h) @ F.T
        return T, tips

    def retarget(self, rec: EpisodeRecord) -> RobotEpisode:
        """Joint states and actions of one human episode (see
        :meth:`simdex.synth.robot.RobotRetargeter.retarget`)."""
        n = rec.n_frames
        if n < 1:
            raise SimdexError(f"{rec.path}: empty episode")
        wrist = np.tile(np.eye(4), (n, 2, 1, 1))
        tips = np.full((n, 2, len(FINGERS), 3), np.nan)
        for h, bit in enumerate((LEFT, RIGHT)):
            wrist[:, h], tips[:, h] = self._targets(rec, h, (rec.valid & bit) > 0)
        for h, side in enumerate(HANDS):  # a finger the hand lacks: no target
            hand = self.emb.hands.get(side)
            for k, f in enumerate(FINGERS):
                if hand is None or f not in hand.tips:
                    tips[:, h, k] = np.nan
        res = self.ik.solve(wrist, tips, self.rest_v)
        state = np.zeros((n, len(self.state_names)))
        state[:, self.ik.indices] = res.values
        action = np.concatenate([state[1:], state[-1:]], axis=0)
        residual = res.residual / self.scale
        for h, bit in enumerate((LEFT, RIGHT)):
            residual[(rec.valid & bit) == 0, h] = np.nan
        self.last_wrist_error = res.wrist_error
        return RobotEpisode(state.astype(np.float32), action.astype(np.float32), residual,
                            rec.valid.astype(np.uint8))

    def features(self) -> dict[str, dict]:
        """LeRobot features of the retargeted episodes."""
        ft = {"dtype": "float32", "shape": [len(self.state_names)], "names": self.state_names}
        return {self.state_feature: dict(ft), "action": dict(ft)}
