"""Dataset joint values against the model's joint limits (``jnt_range`` where ``jnt_limited``).

    >>> found, bad = joint_limit_violations(emb, columns, fk.model)      # doctest: +SKIP
    >>> [v.describe() for v in found]                                      # doctest: +SKIP

A value counts as *beyond* a limit when it passes it by more than the margin,
``max(LIMIT_MARGIN × (upper - lower), LIMIT_FLOOR)`` in model units (radians or metres):
recorded data sits a little past its limits (sensor noise, calibration), while wrong units or
wrong indices (degrees read as radians, an elbow at 1000 rad, a 0–1 hand value of 50) land far
beyond them. Every mapped joint (``hands.*.joints``) is checked in its feature, and the same joint
in the robot-dims target (``robot_dims.action``), which pairs its columns with
``robot_dims.state``'s. Coupled (mimic) joints follow their source and are not checked again.

Used by ``simdex robot import`` (frames beyond are made invalid and counted in ``errors.parquet``;
an episode beyond in every frame is skipped) and by ``simdex robot check``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simdex.robot.embodiment import Embodiment, JointMap

LIMIT_MARGIN = 0.5
"""How far past a joint limit a value may go, as a fraction of the joint's range."""
LIMIT_FLOOR = 0.1
"""The smallest margin (radians or metres), for joints of a small range."""


JointCheck = JointMap
"""A checked column: model joint ``joint`` is read as ``feature[index] * scale + offset``."""


@dataclass(frozen=True)
class JointLimitViolation:
    """One checked column with values beyond its joint's limits by more than the margin.

    Attributes
    ----------
    joint, feature, index       the model joint and the dataset column it is read from
    lower, upper : float        the joint's limits (model units)
    margin : float              allowed excess (model units)
    n_frames : int              frames beyond ``[lower - margin, upper + margin]``
    first_frame : int           the first of them
    observed : (float, float)   min and max of the column, in model units
    source : (float, float)     the same in the dataset's units
    """

    joint: str
    feature: str
    index: int
    lower: float
    upper: float
    margin: float
    n_frames: int
    first_frame: int
    observed: tuple[float, float]
    source: tuple[float, float]

    def describe(self, n_total: int | None = None) -> str:
        """One line: "field 'observation.state'[3] (left_elbow_joint): 2 of 393 frames beyond
        its joint limits [-1.05, 2.09] by more than 1.57 (first frame 5; values 0.856 to 1000,
        in the dataset 0.856 to 1000: wrong units, scale or indices?)"."""
        of = f" of {n_total}" if n_total is not None else ""
        lo, hi = self.observed
        s_lo, s_hi = self.source
        return (f"field {self.feature!r}[{self.index}] ({self.joint}): {self.n_frames}{of} "
                f"frames beyond its joint limits [{self.lower:.3g}, {self.upper:.3g}] by more "
                f"than {self.margin:.3g} (first frame {self.first_frame}; values "
                f"{lo:.4g} to {hi:.4g}, in the dataset {s_lo:.4g} to {s_hi:.4g}: wrong units, "
                "scale or indices?)")


def joint_checks(emb: Embodiment) -> list[JointCheck]:
    """Every (joint, column) pair the embodiment reads joint values from: the hand joint maps,
    and the robot-dims target column paired with each mapped state column."""
    out = [JointCheck(j.joint, j.feature, j.index, j.scale, j.offset)
           for h in emb.hands.values() for j in h.joints]
    by_col = {(c.feature, c.index): c for c in out}
    s_feat = emb.state_feature or emb.robot_feature
    s_idx = emb.state_indices or emb.robot_indices
    for r_i, s_i in zip(emb.robot_indices, s_idx, strict=False):
        c = by_col.get((s_feat, s_i))
        if c is not None and (emb.robot_feature, r_i) not in by_col:
            out.append(JointCheck(c.joint, emb.robot_feature, r_i, c.scale, c.offset))
    return out


def joint_limits(model) -> dict[str, tuple[float, float]]:
    """``{joint name: (lower, upper)}`` of a ``mujoco.MjModel``'s limited joints."""
    import mujoco

    out = {}
    for i in range(model.njnt):
        if model.jnt_limited[i]:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i)
            lo, hi = (float(v) for v in model.jnt_range[i])
            if name and hi > lo:
                out[name] = (lo, hi)
    return out


def margin_of(lower: float, upper: float, margin: float = LIMIT_MARGIN,
              floor: float = LIMIT_FLOOR) -> float:
    return max(margin * (upper - lower), floor)


def joint_limit_violations(emb: Embodiment, columns: dict[str, np.ndarray], model=None,
                           margin: float = LIMIT_MARGIN, floor: float = LIMIT_FLOOR
                           ) -> tuple[list[JointLimitViolation], np.ndarray]:
    """The checked columns whose values pass their joint's limits by more than the margin.

    Parameters
    ----------
    emb : Embodiment            a ``kinematics = "mujoco"`` one (others have no joints: no check)
    columns : dict              feature name -> float64 array of shape (n_frames, dim); columns
                                not present (or too narrow) are not checked
    model : mujoco.MjModel      the compiled model (compiled from ``emb`` when None)
    margin, floor               the allowed excess: ``max(margin × range, floor)``

    Returns
    -------
    violations : list of JointLimitViolation, in :func:`joint_checks` order
    beyond : bool array of shape (n_frames,)    frames with any value beyond
    """
    n = len(next(iter(columns.values()))) if columns else 0
    beyond = np.zeros(n, dtype=bool)
    checks = joint_checks(emb)
    if emb.kinematics != "mujoco" or not checks:
        return [], beyond
    if model is None:
        from simdex.robot.kinematics import compile_model

        model = compile_model(emb)
    limits = joint_limits(model)
    found = []
    for c in checks:
        col = columns.get(c.feature)
        if c.joint not in limits or col is None or c.index >= col.shape[1] or not len(col):
            continue
        lo, hi = limits[c.joint]
        m = margin_of(lo, hi, margin, floor)
        raw = col[:, c.index]
        q = raw * c.scale + c.offset
        bad = (q < lo - m) | (q > hi + m)  # NaN compares False: non-finite is checked elsewhere
        if bad.any():
            beyond |= bad
            found.append(JointLimitViolation(
                c.joint, c.feature, c.index, lo, hi, m, int(bad.sum()),
                int(np.flatnonzero(bad)[0]), (float(np.nanmin(q)), float(np.nanmax(q))),
                (float(np.nanmin(raw)), float(np.nanmax(raw)))))
    return found, beyond


def resampled_flags(flags: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Per-frame flags (n,) bool carried to the resampled frames at positions ``at`` (m,): a
    resampled frame is flagged when either source frame it interpolates is."""
    if not len(flags) or not len(at):
        return np.zeros(len(at), dtype=bool)
    i0 = np.clip(np.floor(at).astype(np.int64), 0, len(flags) - 1)
    i1 = np.minimum(i0 + 1, len(flags) - 1)
    return flags[i0] | (flags[i1] & (at > i0))


def invalidate_frames(rec, frames: np.ndarray) -> None:
    """Make frames ``frames`` (n,) bool of an :class:`~simdex.store.EpisodeRecord` invalid, in
    place: validity bits and mask cleared, action and robot dims zeroed, wrists set to the
    identity (as :func:`simdex.store.sanitize_frames` does for non-finite frames)."""
    from simdex.store import LEFT, RIGHT

    rec.valid = np.where(frames, rec.valid & ~np.uint8(LEFT | RIGHT), rec.valid).astype(np.uint8)
    rec.action = np.where(frames[:, None], 0.0, rec.action).astype(np.float32)
    wrist = np.asarray(rec.wrist, dtype=np.float32).copy()
    wrist[frames] = np.eye(3, 4, dtype=np.float32)
    rec.wrist = wrist
    for name in ("robot", "robot_state"):
        if getattr(rec, name) is not None:
            setattr(rec, name, np.where(frames[:, None], 0.0, getattr(rec, name))
                    .astype(np.float32))
    if rec.mask is not None:
        rec.mask = np.where(frames[:, None], False, rec.mask)
