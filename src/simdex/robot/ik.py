"""Fingertip inverse kinematics: damped least squares on MuJoCo Jacobians.

Retargeting as teleoperation does it: per frame, the hand joints are solved so that the robot's
fingertip sites reach targets given in the robot's *native wrist frame*; the wrist pose itself is
copied, not solved. Each frame starts from the previous frame's solution (warm start), every
step is clipped to the joint ranges, and linear joint couplings of the model (MuJoCo joint
equality constraints ``q1 = c0 + c1 q2``, e.g. the Shadow hand's distal joints) are kept exactly
by solving only for the source joint.

One step (Levenberg–Marquardt / damped least squares)::

    dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e,   e = target − tip (stacked over all reachable fingertips)

with ``J`` from ``mj_jacSite`` (after ``mj_kinematics`` and ``mj_comPos``), restricted to the
solved joints plus ``c1`` times the columns of the joints they drive.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from simdex.errors import SimdexError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IKConfig:
    """Solver settings.

    Attributes
    ----------
    damping : float
        λ in metres. Fingertip Jacobians are a few cm per radian, so 1 cm damps mostly steps
        toward near-singular or unreachable targets.
    iterations : int
        Most iterations per frame (a warm-started frame typically needs 2–6).
    tolerance : float
        Stop when every fingertip is this close to its target (m).
    min_step : float
        Stop when the largest joint step falls below this (rad).
    min_gain : float
        Stop when an iteration brings no fingertip more than this much closer (m): the target is
        out of reach (most human fingertips are, by some millimetres: the hands differ) and the
        solver has settled on the nearest reachable point.
    max_step : float
        Largest joint step per iteration (rad); larger steps are scaled down.
    reseed : float
        A fingertip left farther than this from its target (m) is solved again from the
        sampled configuration whose tip is nearest the target, and the better of the two
        solutions is kept. Warm starts follow the previous frame into local minima when a
        target moves fast (the thumb especially); 0 disables.
    samples : int
        Configurations sampled per finger for the reseeding table (uniform within the limits).
    """

    damping: float = 0.01
    iterations: int = 20
    tolerance: float = 2e-4
    min_step: float = 1e-4
    min_gain: float = 2e-5
    max_step: float = 0.3
    reseed: float = 0.015
    samples: int = 1024


@dataclass(frozen=True)
class HandChain:
    """One hand for the solver.

    Attributes
    ----------
    wrist_site : str            the native wrist frame
    tip_sites : 5 site names    thumb, index, middle, ring, little; "" for a missing finger
    joints : joint names        the joints to solve (hinge or slide); joints they drive through
                                equality constraints follow them
    """

    wrist_site: str
    tip_sites: tuple[str, ...]
    joints: tuple[str, ...]


@dataclass(frozen=True)
class IKResult:
    """Solution of :meth:`FingertipIK.solve` for ``n`` frames and ``H`` hands.

    Attributes
    ----------
    qpos : float64 array of shape (n, nq)       full model configuration per frame (joints
                                                outside the chains at the model's qpos0)
    residual : float64 array of shape (n, H, 5) distance tip to target (m); NaN for a missing
                                                finger
    iterations : int array of shape (n,)
    frames_per_s : float                        solver speed
    """

    qpos: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray
    frames_per_s: float


def _id(model, kind, name: str, what: str) -> int:
    import mujoco

    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise SimdexError(f"model has no {what} {name!r}")
    return int(i)


class FingertipIK:
    """Damped least squares fingertip IK for one or more hands of a MuJoCo model.

    Parameters
    ----------
    model : mujoco.MjModel
    chains : sequence of HandChain
    config : IKConfig, optional
    """

    def __init__(self, model, chains: Sequence[HandChain], config: IKConfig | None = None):
        import mujoco

        self.model, self.chains = model, list(chains)
        self.config = config or IKConfig()
        self.data = mujoco.MjData(model)
        J = mujoco.mjtObj.mjOBJ_JOINT
        S = mujoco.mjtObj.mjOBJ_SITE
        self.wrist_ids = [_id(model, S, c.wrist_site, "site") for c in self.chains]
        self.slots = [(h, k, _id(model, S, s, "site")) for h, c in enumerate(self.chains)
                      for k, s in enumerate(c.tip_sites) if s]
        jids = [_id(model, J, j, "joint") for c in self.chains for j in c.joints]
        self.qadr = np.array([model.jnt_qposadr[j] for j in jids], dtype=np.int64)
        self.dadr = np.array([model.jnt_dofadr[j] for j in jids], dtype=np.int64)
        lo = np.where(model.jnt_limited[jids], model.jnt_range[jids, 0], -np.inf)
        hi = np.where(model.jnt_limited[jids], model.jnt_range[jids, 1], np.inf)
        self.couplings = self._couplings(jids, lo, hi)
        self.lo, self.hi = lo, hi
        self.frames_per_s = 0.0
        self.finger_vars = self._finger_vars(jids)
        self._table: tuple[np.ndarray, np.ndarray] | None = None

    def _finger_vars(self, jids: list[int]) -> list[np.ndarray]:
        """Per slot, the solved joints that move its tip and no other slot's tip."""
        m = self.model
        moves = np.zeros((len(self.slots), len(jids)), dtype=bool)
        for r, (_, _, site) in enumerate(self.slots):
            b = int(m.site_bodyid[site])
            while b > 0:
                moves[r] |= m.jnt_bodyid[jids] == b
                b = int(m.body_parentid[b])
        own = moves & (moves.sum(axis=0) == 1)[None]
        return [np.flatnonzero(row) for row in own]

    def _seed_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(configurations (S, k), local tips (S, K, 3)) sampled once, lazily, seeded."""
        if self._table is None:
            rng = np.random.default_rng(0)
            lo = np.where(np.isfinite(self.lo), self.lo, -np.pi)
            hi = np.where(np.isfinite(self.hi), self.hi, np.pi)
            Q = rng.uniform(lo, hi, size=(self.config.samples, len(lo)))
            tips = np.stack([self.local_tips(q)[[h for h, _, _ in self.slots],
                                                [k for _, k, _ in self.slots]] for q in Q])
            self._table = (Q, tips)
        return self._table

    def _couplings(self, jids: list[int], lo: np.ndarray, hi: np.ndarray) -> list[tuple]:
        """(var index, driven qpos adr, driven dof adr, c0, c1) from joint equalities; narrows
        ``lo``/``hi`` in place so that driven joints stay within their own ranges."""
        import mujoco

        m, out = self.model, []
        for e in range(m.neq):
            if m.eq_type[e] != mujoco.mjtEq.mjEQ_JOINT or m.eq_obj2id[e] not in jids:
                continue
            c = m.eq_data[e, :5]
            if np.any(np.abs(c[2:]) > 1e-12) or abs(c[1]) < 1e-12:
                raise SimdexError(f"equality {e}: only linear joint couplings are supported")
            v, j1 = jids.index(int(m.eq_obj2id[e])), int(m.eq_obj1id[e])
            out.append((v, int(m.jnt_qposadr[j1]), int(m.jnt_dofadr[j1]), float(c[0]),
                        float(c[1])))
            if m.jnt_limited[j1]:
                b = sorted((m.jnt_range[j1] - c[0]) / c[1])
                lo[v], hi[v] = max(lo[v], b[0]), min(hi[v], b[1])
        return out

    # -- kinematics -----------------------------------------------------------------------
    def _set(self, q: np.ndarray) -> None:
        import mujoco

        qpos = self.data.qpos
        qpos[self.qadr] = q
        for v, adr, _, c0, c1 in self.couplings:
            qpos[adr] = c0 + c1 * q[v]
        mujoco.mj_kinematics(self.model, self.data)

    def wrist_poses(self) -> np.ndarray:
        """World poses (H, 4, 4) of the wrist sites in the current configuration."""
        d = self.data
        T = np.tile(np.eye(4), (len(self.chains), 1, 1))
        for h, i in enumerate(self.wrist_ids):
            T[h, :3, :3], T[h, :3, 3] = d.site_xmat[i].reshape(3, 3), d.site_xpos[i]
        return T

    def local_tips(self, q: np.ndarray) -> np.ndarray:
        """Fingertips (H, 5, 3) in each native wrist frame for solved joints ``q``; NaN where
        a finger is missing."""
        self._set(q)
        T = self.wrist_poses()
        out = np.full((len(self.chains), 5, 3), np.nan)
        for h, k, i in self.slots:
            out[h, k] = T[h, :3, :3].T @ (self.data.site_xpos[i] - T[h, :3, 3])
        return out

    def rest(self) -> np.ndarray:
        """Solved-joint values (k,) of the model's ``qpos0``, clipped into range."""
        return np.clip(self.model.qpos0[self.qadr], self.lo, self.hi)

    # -- the solver -----------------------------------------------------------------------
    def _jacobian(self, rows: np.ndarray) -> np.ndarray:
        import mujoco

        m, d = self.model, self.data
        mujoco.mj_comPos(m, d)
        jac = np.zeros((3, m.nv))
        J = np.zeros((3 * len(rows), m.nv))
        for r, s in enumerate(rows):
            mujoco.mj_jacSite(m, d, jac, None, self.slots[s][2])
            J[3 * r:3 * r + 3] = jac
        Jq = J[:, self.dadr]
        for v, _, dof, _, c1 in self.couplings:
            Jq[:, v] += c1 * J[:, dof]
        return Jq

    def _solve_frame(self, q: np.ndarray, world: np.ndarray, ok: np.ndarray) -> tuple[
            np.ndarray, np.ndarray, int]:
        """Iterate from ``q`` toward world targets ``world`` (K, 3) of slots ``ok`` (K,)."""
        cfg, d = self.config, self.data
        site = np.array([i for _, _, i in self.slots])
        rows = np.flatnonzero(ok)
        damp = cfg.damping ** 2 * np.eye(3 * len(rows))
        it, last = 0, np.inf
        for it in range(1, cfg.iterations + 1):  # noqa: B007 (the count is returned)
            self._set(q)
            err = world[rows] - d.site_xpos[site[rows]]
            dist = np.linalg.norm(err, axis=1) if len(rows) else np.zeros(1)
            if dist.max() < cfg.tolerance or np.max(last - dist) < cfg.min_gain:
                break
            last = dist
            J = self._jacobian(rows)
            dq = J.T @ np.linalg.solve(J @ J.T + damp, err.reshape(-1))
            big = np.abs(dq).max()
            if big > cfg.max_step:
                dq *= cfg.max_step / big
            q_new = np.clip(q + dq, self.lo, self.hi)
            if np.abs(q_new - q).max() < cfg.min_step:
                q = q_new
                break
            q = q_new
        self._set(q)
        res = np.linalg.norm(world - d.site_xpos[site], axis=1)
        return q, res, it

    def _reseed(self, q: np.ndarray, res: np.ndarray, world: np.ndarray, ok: np.ndarray,
                local: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
        """Solve the fingers farther than ``limit`` again from their nearest sampled
        configurations; keep, per finger, whichever solution ends closer. Leaves
        ``self.data`` at the result."""
        Q, tips = self._seed_table()
        far = np.flatnonzero(ok & (res > limit))
        q_seed = q.copy()
        for r in far:
            h, k, _ = self.slots[r]
            best = np.argmin(np.linalg.norm(tips[:, r] - local[h, k], axis=1))
            q_seed[self.finger_vars[r]] = Q[best, self.finger_vars[r]]
        q2, res2, _ = self._solve_frame(q_seed, world, ok)
        better = [r for r in far if res2[r] < res[r]]
        for r in better:
            q[self.finger_vars[r]] = q2[self.finger_vars[r]]
            res[r] = res2[r]
        self._set(q)
        return q, res

    def solve(self, targets: np.ndarray, q0: np.ndarray | None = None) -> IKResult:
        """Solve every frame of an episode, each warm-started from the one before.

        Parameters
        ----------
        targets : float array of shape (n, H, 5, 3)
            Fingertip targets in each hand's native wrist frame (metres, already scaled to the
            robot hand). NaN rows are not solved for (a missing finger, or no target).
        q0 : float array of shape (k,), optional
            Start of the first frame; the model's rest pose by default.

        Returns
        -------
        IKResult
        """
        n = len(targets)
        H = len(self.chains)
        if targets.shape[1:] != (H, 5, 3):
            raise SimdexError(f"IK targets have shape {targets.shape}, expected (n, {H}, 5, 3)")
        self.data.qpos[:] = self.model.qpos0
        q = self.rest() if q0 is None else np.clip(np.asarray(q0, np.float64), self.lo, self.hi)
        self._set(q)
        Tw = self.wrist_poses()  # fixed: nothing upstream of the wrists is solved
        qpos = np.zeros((n, self.model.nq))
        residual = np.full((n, H, 5), np.nan)
        iters = np.zeros(n, dtype=np.int64)
        t0 = time.perf_counter()
        for t in range(n):
            world = np.array([Tw[h, :3, :3] @ targets[t, h, k] + Tw[h, :3, 3]
                              for h, k, _ in self.slots])
            ok = np.isfinite(world).all(axis=1)
            q, res, iters[t] = self._solve_frame(q, world, ok)
            # the first frame is a cold start: reseed every finger that is not there yet
            limit = self.config.reseed if t else 1e-3
            if self.config.reseed > 0 and np.any(ok & (res > limit)):
                q, res = self._reseed(q, res, world, ok, targets[t], limit)
            qpos[t] = self.data.qpos
            for r, (h, k, _) in enumerate(self.slots):
                residual[t, h, k] = res[r] if ok[r] else np.nan
        dt = time.perf_counter() - t0
        self.frames_per_s = n / dt if dt > 0 else float("inf")
        log.debug("IK: %d frames in %.3f s (%.0f frames/s, %.1f iterations/frame)", n, dt,
                  self.frames_per_s, iters.mean() if n else 0.0)
        return IKResult(qpos, residual, iters, self.frames_per_s)


def forward_local_tips(model, qpos: np.ndarray, chains: Sequence[HandChain]) -> np.ndarray:
    """Minimal FK check: fingertips in each native wrist frame for full configurations.

    Parameters
    ----------
    model : mujoco.MjModel
    qpos : float array of shape (n, nq)
    chains : the hands

    Returns
    -------
    float64 array of shape (n, H, 5, 3); NaN for a missing finger
    """
    import mujoco

    d = mujoco.MjData(model)
    S = mujoco.mjtObj.mjOBJ_SITE
    out = np.full((len(qpos), len(chains), 5, 3), np.nan)
    for t, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        for h, c in enumerate(chains):
            w = _id(model, S, c.wrist_site, "site")
            R, o = d.site_xmat[w].reshape(3, 3), d.site_xpos[w]
            for k, s in enumerate(c.tip_sites):
                if s:
                    out[t, h, k] = R.T @ (d.site_xpos[_id(model, S, s, "site")] - o)
    return out
