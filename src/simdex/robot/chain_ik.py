"""Whole-chain inverse kinematics: arms and hands solved in the dataset's own joint values.

:class:`simdex.robot.ik.FingertipIK` solves fingers below a wrist whose pose is copied. A robot
arm (ALOHA's ViperX, the G1's) has no such free wrist: its pose comes out of the arm's joints.
:class:`ChainIK` solves every mapped joint of the embodiment:

1. **the arm** (the variables that move the wrist frame): damped least squares on the wrist's
   6-D pose error, ``e = [p* − p, w · rotvec(R* Rᵀ)]`` (``w`` =
   :attr:`ChainIKConfig.rotation_weight` metres per radian), with the Jacobian of the wrist
   point from ``mj_jac`` (translational and rotational rows);
2. **the fingers** (the variables that move a fingertip and no wrist): damped least squares on
   the fingertip positions, the targets given in the *reached* wrist frame, so a wrist that
   cannot reach its target never drags the fingers along.

The variables are the values of the embodiment's state feature, not model joints:
``joint = value · scale + offset`` for every joint that reads the value (two mirrored jaws
reading one gripper value move together), and ``coupled`` joints follow their source. Each
variable's range is the intersection of the ranges of the joints it drives, mapped back through
their scales; every step is clipped into it. Wrists and fingertips may be bodies or sites (with
offsets): URDFs need no sites. Joints the embodiment does not map stay at ``qpos0``, as
:class:`simdex.robot.kinematics.ForwardKinematics` reads them on import.

Each frame starts from the previous frame's solution (warm start); the first from the rest
pose (:func:`simdex.robot.kinematics.rest_qpos`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from simdex.errors import SimdexError
from simdex.layout import FINGERS
from simdex.representation import rotvec

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChainIKConfig:
    """Solver settings.

    Attributes
    ----------
    damping : float            λ (m): damps steps toward singular or unreachable targets
    rotation_weight : float    m per radian of wrist orientation error (0.3: 10° weigh 5 cm)
    iterations : int           most iterations per frame and stage (warm starts need few)
    first_iterations : int     most iterations of the first frame (a cold start)
    tolerance : float          stop when every error is this small (m)
    min_gain : float           stop when an iteration improves the error by less (m)
    max_step : float           largest change of one variable per iteration (its units)
    restarts : int             the first frame is also solved from this many seeded random
                               arm configurations, the closest kept (a cold start from rest can
                               settle against a joint limit)
    """

    damping: float = 0.02
    rotation_weight: float = 0.3
    iterations: int = 25
    first_iterations: int = 200
    tolerance: float = 5e-4
    min_gain: float = 2e-5
    max_step: float = 0.25
    restarts: int = 8


@dataclass(frozen=True)
class ChainResult:
    """:meth:`ChainIK.solve` for ``n`` frames and ``H`` hands.

    Attributes
    ----------
    values : float64 array of shape (n, V)     the variables (state feature values)
    wrist_error : float64 array of shape (n, H, 2)  position (m) and angle (rad) to the target
    residual : float64 array of shape (n, H, 5)     fingertip to target (m); NaN: no target
    """

    values: np.ndarray
    wrist_error: np.ndarray
    residual: np.ndarray


class ChainIK:
    """Whole-chain IK over an embodiment's state feature.

    Parameters
    ----------
    fk : simdex.robot.kinematics.ForwardKinematics     the compiled embodiment
    feature : str                                      the state feature the joints read
    config : ChainIKConfig, optional
    """

    def __init__(self, fk, feature: str, config: ChainIKConfig | None = None):
        import mujoco

        self.fk, self.model = fk, fk.model
        self.config = config or ChainIKConfig()
        self.data = mujoco.MjData(self.model)
        m = self.model
        hands = [h for h in fk.hands if h is not None]
        maps = [j for h in hands for j in h.joints if j.feature == feature]
        self.indices = sorted({j.index for j in maps})  # variable k is feature[indices[k]]
        col = {i: k for k, i in enumerate(self.indices)}
        drives: list[list[tuple[int, float, float]]] = [[] for _ in self.indices]
        for j in maps:
            drives[col[j.index]].append((m.joint(j.joint).id, j.scale, j.offset))
        for h in hands:  # a coupled joint follows its source: value · scale · mult + ...
            src = {j.joint: j for j in h.joints if j.feature == feature}
            for c in h.coupled:
                if c.source in src:
                    j = src[c.source]
                    drives[col[j.index]].append((m.joint(c.joint).id, j.scale * c.multiplier,
                                                 j.offset * c.multiplier + c.offset))
        self.drives = drives
        self.lo, self.hi = self._ranges()
        self.D = np.zeros((m.nv, len(self.indices)))  # dof velocity per unit of each variable
        for k, dr in enumerate(drives):
            for jid, s, _ in dr:
                self.D[m.jnt_dofadr[jid], k] += s
        self.wrists, self.tips = self._points()
        moves = self._moves()
        wrist_bodies = [b for b, _, _ in self.wrists if b >= 0]
        moves_wrist = moves[:, wrist_bodies].any(axis=1)
        self.arm_vars = np.flatnonzero(moves_wrist)
        self.finger_vars = np.flatnonzero(~moves_wrist & moves[:, [b for b, _, _, _, _ in
                                                                   self.tips]].any(axis=1))
        self.frames_per_s = 0.0

    # -- set-up ---------------------------------------------------------------------------
    def _ranges(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        lo = np.full(len(self.indices), -np.inf)
        hi = np.full(len(self.indices), np.inf)
        for k, dr in enumerate(self.drives):
            for jid, s, off in dr:
                if m.jnt_limited[jid] and abs(s) > 1e-12:
                    a, b = sorted((m.jnt_range[jid] - off) / s)
                    lo[k], hi[k] = max(lo[k], a), min(hi[k], b)
            if lo[k] > hi[k]:
                raise SimdexError(f"{self.fk.emb.path}: feature index {self.indices[k]} drives "
                                  "joints whose ranges do not overlap (check scale and offset)")
        return lo, hi

    def _points(self) -> tuple[list, list]:
        """Per hand (wrist body, is_site, ref) and per tip (body, hand, finger, is_site, ref)."""
        m = self.model
        wrists: list = [(-1, False, None)] * 2
        tips = []
        for h, slot, ref in self.fk.refs:
            is_site, i, _ = ref
            body = int(m.site_bodyid[i]) if is_site else int(i)
            if slot == 0:
                wrists[h] = (body, is_site, ref)
            else:
                tips.append((body, h, slot - 1, is_site, ref))
        return wrists, tips

    def _moves(self) -> np.ndarray:
        """bool (V, nbody): the variable moves the body (drives a joint on it or above)."""
        m = self.model
        out = np.zeros((len(self.indices), m.nbody), dtype=bool)
        for b in range(1, m.nbody):
            chain, a = set(), b
            while a > 0:
                chain.add(a)
                a = int(m.body_parentid[a])
            for k, dr in enumerate(self.drives):
                out[k, b] = any(int(m.jnt_bodyid[jid]) in chain for jid, _, _ in dr)
        return out

    # -- kinematics -----------------------------------------------------------------------
    def joint_qpos(self, v: np.ndarray) -> np.ndarray:
        """The full configuration (nq,) for variables ``v`` (V,): unmapped joints at qpos0."""
        q = self.model.qpos0.copy()
        for k, dr in enumerate(self.drives):
            for jid, s, off in dr:
                q[self.model.jnt_qposadr[jid]] = v[k] * s + off
        return q

    def _set(self, v: np.ndarray) -> None:
        import mujoco

        self.data.qpos[:] = self.joint_qpos(v)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    def wrist_poses(self) -> np.ndarray:
        """World poses (2, 4, 4) of the wrist frames now (identity for a missing hand)."""
        T = np.tile(np.eye(4), (2, 1, 1))
        for h, (_, _, ref) in enumerate(self.wrists):
            if ref is not None:
                T[h] = _pose(self.data, ref)
        return T

    def local_tips(self, v: np.ndarray) -> np.ndarray:
        """Fingertips (2, 5, 3) in each native wrist frame for variables ``v``; NaN where a
        finger is missing."""
        self._set(v)
        T = self.wrist_poses()
        out = np.full((2, len(FINGERS), 3), np.nan)
        for _, h, k, _, ref in self.tips:
            p = _pose(self.data, ref)[:3, 3]
            out[h, k] = T[h, :3, :3].T @ (p - T[h, :3, 3])
        return out

    def rest(self) -> np.ndarray:
        """Variables (V,) of the rest pose: the mean of each variable's joints' rest values
        mapped back (qpos0 clamped into range), clipped into the variable's range."""
        from simdex.robot.kinematics import rest_qpos

        q = rest_qpos(self.model)
        v = np.array([np.mean([(q[self.model.jnt_qposadr[j]] - off) / s for j, s, off in dr])
                      for dr in self.drives])
        return np.clip(v, self.lo, self.hi)

    def _jac(self, ref, rot: bool) -> np.ndarray:
        """(3 or 6, V) Jacobian of a reference point (and frame) in the variables."""
        import mujoco

        m = self.model
        is_site, i, _ = ref
        body = int(m.site_bodyid[i]) if is_site else int(i)
        point = _pose(self.data, ref)[:3, 3]
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, self.data, jp, jr, point, body)
        J = np.vstack([jp, jr * self.config.rotation_weight]) if rot else jp
        return J @ self.D

    # -- the solver -----------------------------------------------------------------------
    def _errors(self, targets: list, vars_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stacked error and Jacobian (on ``vars_``) of the targets ``(ref, T or p)``."""
        w = self.config.rotation_weight
        err, jac = [], []
        for ref, tgt in targets:
            T = _pose(self.data, ref)
            if tgt.shape == (4, 4):
                err += [tgt[:3, 3] - T[:3, 3], w * rotvec(tgt[:3, :3] @ T[:3, :3].T)]
                jac.append(self._jac(ref, True)[:, vars_])
            else:
                err.append(tgt - T[:3, 3])
                jac.append(self._jac(ref, False)[:, vars_])
        return np.concatenate(err), np.vstack(jac)

    def _stage(self, v: np.ndarray, targets: list, vars_: np.ndarray, iterations: int
               ) -> np.ndarray:
        """Damped least squares on ``vars_`` toward ``targets``; returns the new ``v``."""
        cfg = self.config
        if not targets or not len(vars_):
            return v
        last = np.inf
        for _ in range(iterations):
            self._set(v)
            e, J = self._errors(targets, vars_)
            size = float(np.abs(e).max())
            if size < cfg.tolerance or last - size < cfg.min_gain:
                break
            last = size
            damp = cfg.damping ** 2 * np.eye(len(e))
            dv = J.T @ np.linalg.solve(J @ J.T + damp, e)
            x = v[vars_]
            stuck = ((x <= self.lo[vars_] + 1e-9) & (dv < 0)) | ((x >= self.hi[vars_] - 1e-9)
                                                                 & (dv > 0))
            if stuck.any():  # a variable pressed on its limit: solve with the others only
                Jf = J[:, ~stuck]
                dv = np.zeros_like(dv)
                dv[~stuck] = Jf.T @ np.linalg.solve(Jf @ Jf.T + damp, e)
            big = np.abs(dv).max() if len(dv) else 0.0
            if big == 0.0:
                break
            if big > cfg.max_step:
                dv *= cfg.max_step / big
            v = v.copy()
            v[vars_] = np.clip(v[vars_] + dv, self.lo[vars_], self.hi[vars_])
        self._set(v)
        return v

    def _first(self, v: np.ndarray, arm: list) -> np.ndarray:
        """The first frame's arm: from ``v`` and from seeded random starts, the closest."""
        cfg, a = self.config, self.arm_vars
        rng = np.random.default_rng(0)
        lo = np.where(np.isfinite(self.lo[a]), self.lo[a], -np.pi)
        hi = np.where(np.isfinite(self.hi[a]), self.hi[a], np.pi)
        best, best_err = v, np.inf
        for r in range(1 + cfg.restarts):
            start = v.copy()
            if r:
                start[a] = rng.uniform(lo, hi)
            out = self._stage(start, arm, a, cfg.first_iterations)
            err = float(np.linalg.norm(self._errors(arm, a)[0])) if arm else 0.0
            if err < best_err - 1e-9:
                best, best_err = out, err
        self._set(best)
        return best

    def solve(self, wrist: np.ndarray, tips: np.ndarray, v0: np.ndarray | None = None
              ) -> ChainResult:
        """Solve every frame of an episode, each warm-started from the one before.

        Parameters
        ----------
        wrist : float array of shape (n, 2, 4, 4)
            Target world poses of the native wrist frames (a missing hand's are ignored).
        tips : float array of shape (n, 2, 5, 3)
            Fingertip targets in each native wrist frame (m, robot scale); NaN: no target.
        v0 : float array of shape (V,), optional      the first frame's start (rest pose)

        Returns
        -------
        ChainResult
        """
        n = len(wrist)
        if wrist.shape[1:] != (2, 4, 4) or tips.shape != (n, 2, len(FINGERS), 3):
            raise SimdexError(f"chain IK targets have shapes {wrist.shape} and {tips.shape}")
        cfg = self.config
        v = self.rest() if v0 is None else np.clip(np.asarray(v0, np.float64), self.lo, self.hi)
        values = np.zeros((n, len(v)))
        werr = np.full((n, 2, 2), np.nan)
        residual = np.full((n, 2, len(FINGERS)), np.nan)
        t0 = time.perf_counter()
        for t in range(n):
            arm = [(ref, wrist[t, h]) for h, (_, _, ref) in enumerate(self.wrists)
                   if ref is not None]
            v = self._first(v, arm) if t == 0 else self._stage(v, arm, self.arm_vars,
                                                               cfg.iterations)
            Tw = self.wrist_poses()  # the reached wrists: the fingers' frame
            fingers = [(ref, Tw[h, :3, :3] @ tips[t, h, k] + Tw[h, :3, 3])
                       for _, h, k, _, ref in self.tips if np.isfinite(tips[t, h, k]).all()]
            v = self._stage(v, fingers, self.finger_vars,
                            cfg.first_iterations if t == 0 else cfg.iterations)
            values[t] = v
            Tw = self.wrist_poses()
            for h, (_, _, ref) in enumerate(self.wrists):
                if ref is not None:
                    werr[t, h] = (np.linalg.norm(wrist[t, h, :3, 3] - Tw[h, :3, 3]),
                                  np.linalg.norm(rotvec(wrist[t, h, :3, :3] @ Tw[h, :3, :3].T)))
            for _, h, k, _, ref in self.tips:
                if np.isfinite(tips[t, h, k]).all():
                    target = Tw[h, :3, :3] @ tips[t, h, k] + Tw[h, :3, 3]
                    residual[t, h, k] = np.linalg.norm(_pose(self.data, ref)[:3, 3] - target)
        dt = time.perf_counter() - t0
        self.frames_per_s = n / dt if dt > 0 else float("inf")
        log.debug("chain IK: %d frames in %.3f s (%.0f frames/s)", n, dt, self.frames_per_s)
        return ChainResult(values, werr, residual)


def _pose(data, ref) -> np.ndarray:
    """World pose (4, 4) of a resolved reference ``(is_site, id, offset)`` in ``data``."""
    is_site, i, off = ref
    R = (data.site_xmat if is_site else data.xmat)[i].reshape(3, 3)
    o = (data.site_xpos if is_site else data.xpos)[i]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, o + R @ np.asarray(off)
    return T
