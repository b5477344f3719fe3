"""Embodiment alignment: a robot's hand measured in the human's frame, estimated from data.

    >>> from simdex.robot.align import fit_alignment                    # doctest: +SKIP
    >>> alignment = fit_alignment(RobotStore.open("out/robot"), Pool.open("out/pool"))
    >>> RobotStore.open("out/robot").set_alignment(alignment)

Retargeting puts a robot's fingertips in *its* canonical wrist frame, whose origin is the wrist
site the embodiment file names, whose axes come from the model's knuckles, and whose size is the
robot hand's. None of the three need agree with where ARKit puts the human wrist joint. Stage I
and Stage II compare wrist-local fingertips and wrist motion, so a few centimetres of site offset
decide what is retrieved (``docs/benchmarks.md``, "robustness").

Per hand the alignment is a similarity transform of the wrist frame:

- ``offset`` δ (3,), metres in the robot's canonical wrist frame: where the human wrist sits;
- ``rotation`` Q (a rotation vector, bounded by :data:`ROTATION_LIMIT_DEG`): the human wrist
  frame's axes in the robot's;
- ``scale`` s: human hand size over robot hand size (fingertips only; the arm's motion is
  not rescaled).

Applied to a robot frame it moves the wrist site and turns the frame, as if the embodiment had
named the human wrist: ``o' = o + R δ``, ``R' = R Q``, so the fingertips become
``p' = s Qᵀ(p − δ)`` and the wrist deltas are those of the moved, turned frame (computed from
the stored deltas, :meth:`Alignment.apply`). It is estimated by trimmed ICP: alternate, for a
sample of the robot's fingertip states, the nearest pool state (all fingertips of the hand at
once, the space Stage I searches) with the closed-form similarity Procrustes fit (Umeyama) of
the matched fingertips, keeping the best :data:`TRIM` of the pairs; from several starts, on a
seeded sample. Deterministic for a fixed seed. A hand with two fingertips or fewer (a
parallel-jaw gripper) is fitted with the scale kept at 1 and no rotation (:data:`FEW_TIPS`):
two jaw tips determine where the wrist is, not how the frame turns about the jaws' line nor
how large the hand is, and it starts from the matched centroids only, so that its answer does
not depend on where the file put the wrist site (measured: ``docs/benchmarks.md``, "A gripper
under corrupted retargeting").

The speed ratio compares the wrist translation speeds of the moving frames on both sides; it
suggests the playback rates (``MineConfig.time_scales``) at which anchors are compared.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from simdex.errors import SimdexError
from simdex.layout import FINGERS, HANDS, SHARED_DIM, delta_slice, finger_slice, tips_slice
from simdex.representation import rotvec, rotvec_to_matrix
from simdex.store import LEFT, RIGHT, Store, pack_wrist, unpack_wrist

log = logging.getLogger(__name__)

ROTATION_LIMIT_DEG = 35.0
"""Largest wrist-frame rotation the fit may use. Knuckle-defined frames of real hands agree to
well under this (the G1 + Inspire fit turns its frame by a few degrees); a larger rotation
usually means the fit is explaining different postures, not a different frame."""
SCALE_RANGE = (0.5, 2.0)
"""Smallest and largest hand-size ratio the fit may use."""
FEW_TIPS = 2
"""A hand with this many fingertips or fewer (a parallel-jaw gripper: thumb and index jaw) is
fitted constrained: two points that mostly move along one line (the jaws closing) cannot
determine a rotation about that line, nor a scale apart from how far the jaws open (which is
the robot's, not a size), so the fit keeps the scale at 1 and bounds the rotation by
:data:`FEW_TIPS_ROTATION_DEG` (0: the offset alone, which the matched pairs do determine)."""
FEW_TIPS_ROTATION_DEG = 0.0
"""The rotation bound of a hand with :data:`FEW_TIPS` fingertips or fewer: none, the offset
alone is fitted (measured against a 10° bound and an unconstrained fit in
``docs/benchmarks.md``, "A gripper under corrupted retargeting": the most robust of the three
under injected offsets and rotations)."""

TRIM = 0.8
"""Share of matched robot states (the closest) each Procrustes step fits."""
MOVING_SHARE = 0.1
"""A frame counts as moving for the speed ratio when its wrist speed exceeds this share of its
side's 95th-percentile speed: a threshold relative to each side, so a demonstration played f
times slower gives exactly f times the ratio (an absolute threshold would drop its slow frames
and raise its median)."""


@dataclass(frozen=True)
class AlignSettings:
    """How a fit samples and iterates (recorded with the alignment).

    Attributes
    ----------
    pool_samples : pool states each hand is matched against (seeded sample)
    robot_frames : robot states fitted per hand (evenly spaced over the store)
    iterations : most ICP steps per start (refinement)
    tolerance : a step that moves no fingertip by more than this (m) has converged
    rotation_limit_deg, trim : see the module constants
    seed : the pool sample's seed
    few_tips_rotation_deg, few_tips_fixed_scale : the constraints of a hand with
        :data:`FEW_TIPS` fingertips or fewer (a bound above ``rotation_limit_deg`` and False
        fit such a hand as any other)
    """

    pool_samples: int = 50_000
    robot_frames: int = 3_000
    iterations: int = 60
    tolerance: float = 1e-5
    rotation_limit_deg: float = ROTATION_LIMIT_DEG
    trim: float = TRIM
    seed: int = 0
    few_tips_rotation_deg: float = FEW_TIPS_ROTATION_DEG
    few_tips_fixed_scale: bool = True


@dataclass(frozen=True)
class HandAlignment:
    """One hand's transform and how well it fits.

    Attributes
    ----------
    offset : (3,) metres, robot canonical wrist frame
    rotation : (3,) rotation vector of Q, radians
    scale : human / robot hand size
    residual_before, residual_after : RMS distance (m) of a fingertip to its matched pool
        state's, over the trimmed pairs, without and with the transform
    iterations, converged : the chosen start's ICP steps and whether it settled
    at_rotation_limit, at_scale_limit : the fit pressed against a bound
    frames, pool_samples : states fitted
    few_tips : fitted under the constraints of a hand of :data:`FEW_TIPS` fingertips or fewer
    """

    offset: tuple[float, float, float]
    rotation: tuple[float, float, float]
    scale: float
    residual_before: float
    residual_after: float
    iterations: int
    converged: bool
    at_rotation_limit: bool
    at_scale_limit: bool
    frames: int
    pool_samples: int
    few_tips: bool = False

    @property
    def rotation_deg(self) -> float:
        return math.degrees(float(np.linalg.norm(self.rotation)))

    def problems(self) -> list[str]:
        """What to warn about: not converged, on the rotation limit, on a scale bound (a hand
        with :data:`FEW_TIPS` tips or fewer is bounded on purpose: its bound is no warning)."""
        return [w for w, bad in (("did not converge", not self.converged),
                                 ("reached the rotation limit",
                                  self.at_rotation_limit and not self.few_tips),
                                 ("reached a scale bound", self.at_scale_limit)) if bad]

    def matrix(self) -> np.ndarray:
        """Q (3, 3)."""
        return rotvec_to_matrix(np.asarray(self.rotation, np.float64))


@dataclass(frozen=True)
class Alignment:
    """Per-hand transforms of a robot store, the speed ratio, and what they were fitted to.

    Attributes
    ----------
    hands : "left"/"right" -> HandAlignment (the hands the robot has)
    speed_ratio : median moving wrist speed, pool over robot (None: too few moving frames)
    pool : {"path", "sha256"} of the pool fitted to (``simdex.cascade.mine.store_checksum``)
    settings : the :class:`AlignSettings` used
    """

    hands: dict[str, HandAlignment]
    speed_ratio: float | None
    pool: dict
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"hands": {k: asdict(v) for k, v in self.hands.items()},
                "speed_ratio": self.speed_ratio, "pool": dict(self.pool),
                "settings": dict(self.settings)}

    @classmethod
    def from_dict(cls, d: dict) -> Alignment:
        hands = {k: HandAlignment(**{**v, "offset": tuple(v["offset"]),
                                     "rotation": tuple(v["rotation"])})
                 for k, v in d["hands"].items()}
        return cls(hands, d.get("speed_ratio"), d.get("pool", {}), d.get("settings", {}))

    def apply(self, action: np.ndarray, wrist: np.ndarray, mask: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray]:
        """The aligned shared action and wrist poses of a store's frames.

        Parameters
        ----------
        action : (n, 42) float16 as stored;  wrist : (n, 2, 7) float16 packed poses
        mask : (n, 88) bool (robot stores) or None: entries it marks invalid stay zero

        Returns
        -------
        action : (n, 42) float16;  wrist : (n, 2, 7) float16
        """
        out = np.asarray(action, np.float32).copy()
        poses = unpack_wrist(np.asarray(wrist))
        for h, side in enumerate(HANDS):
            a = self.hands.get(side)
            if a is None:
                continue
            Q, d, s = a.matrix(), np.asarray(a.offset, np.float64), a.scale
            tips = out[:, tips_slice(h)].reshape(-1, 5, 3).astype(np.float64)
            out[:, tips_slice(h)] = (s * (tips - d) @ Q).reshape(-1, 15)  # s Qᵀ(p − δ)
            dl = out[:, delta_slice(h)].astype(np.float64)
            step = rotvec_to_matrix(dl[:, 3:])                       # R_tᵀ R_{t+1}
            moved = dl[:, :3] + np.einsum("nij,j->ni", step - np.eye(3), d)
            out[:, delta_slice(h).start:delta_slice(h).start + 3] = moved @ Q
            out[:, delta_slice(h).start + 3:delta_slice(h).stop] = dl[:, 3:] @ Q
            R, o = poses[:, h, :, :3].astype(np.float64), poses[:, h, :, 3].astype(np.float64)
            poses[:, h, :, 3] = o + R @ d
            poses[:, h, :, :3] = R @ Q
        if mask is not None:
            out[~np.asarray(mask[:, :SHARED_DIM])] = 0.0
        return out.astype(np.float16), pack_wrist(poses)


def finger_set(store: Store) -> np.ndarray:
    """Which fingertips each hand of a store has: bool (2, 5). A pool has all of them; a robot
    store those of its embodiment (from its mask); a hand the robot lacks counts as complete
    (no anchor uses it)."""
    out = np.ones((2, len(FINGERS)), bool)
    if store.mask is None or store.n_frames == 0:
        return out
    valid = np.asarray(store.valid)
    for h, bit in enumerate((LEFT, RIGHT)):
        rows = np.flatnonzero(valid & bit)
        if len(rows):
            m = np.asarray(store.mask[rows[: 1 << 12]])
            out[h] = [m[:, finger_slice(h, k)].any() for k in range(len(FINGERS))]
    return out


# ---------------------------------------------------------------------------------------------
# The fit.


def similarity_fit(x: np.ndarray, y: np.ndarray, limit_rad: float,
                   scale_range: tuple[float, float] = SCALE_RANGE, fixed_scale: bool = False
                   ) -> tuple[np.ndarray, float, np.ndarray, bool, bool]:
    """Least-squares ``y ≈ s R x + t`` over matched points (Umeyama 1991), R bounded.

    Parameters
    ----------
    x, y : (m, 3) matched points
    limit_rad : largest rotation angle; a larger optimum is shortened to it along its axis
        (then s and t are refitted for that R)
    fixed_scale : keep s = 1 (a rigid fit; never "on a bound")

    Returns
    -------
    R (3, 3), s, t (3,), whether R sits on the limit, whether s sits on a bound
    """
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    U, _, Vt = np.linalg.svd(yc.T @ xc)
    E = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ E @ Vt
    v = rotvec(R)
    angle = float(np.linalg.norm(v))
    on_limit = angle > limit_rad
    if on_limit:
        R = rotvec_to_matrix(v * (limit_rad / angle))
    s = float(np.sum(yc * (xc @ R.T)) / max(float(np.sum(xc * xc)), 1e-18))
    on_bound = not (scale_range[0] <= s <= scale_range[1]) and not fixed_scale
    s = 1.0 if fixed_scale else float(np.clip(s, *scale_range))
    return R, s, my - s * R @ mx, on_limit, on_bound


def _icp(x: np.ndarray, index, pool_pts: np.ndarray, start: tuple[np.ndarray, float, np.ndarray],
         iterations: int, tol: float, trim: float, limit: float, fixed_scale: bool = False
         ) -> dict:
    """Trimmed ICP from one start. x (m, f, 3) robot states; ``index`` searches the pool's
    (n, f·3) states ``pool_pts``. Returns R, s, t, residual, iterations, converged, bounds."""
    R, s, t = start
    m, f = x.shape[:2]
    keep_n = max(1, int(math.ceil(trim * m)))
    flat = x.reshape(-1, 3)
    on_limit = on_bound = False
    converged = False
    it = 0
    while it < iterations:
        it += 1
        xt = (s * flat @ R.T + t).reshape(m, f * 3).astype(np.float32)
        dist, nn = index.search(xt, 1)
        keep = np.argsort(dist[:, 0], kind="stable")[:keep_n]
        y = pool_pts[nn[keep, 0]].reshape(-1, 3).astype(np.float64)
        R2, s2, t2, on_limit, on_bound = similarity_fit(x[keep].reshape(-1, 3), y, limit,
                                                        fixed_scale=fixed_scale)
        moved = np.abs((s2 * flat @ R2.T + t2) - (s * flat @ R.T + t)).max()
        R, s, t = R2, s2, t2
        if moved < tol:
            converged = True
            break
    xt = (s * flat @ R.T + t).reshape(m, f * 3).astype(np.float32)
    dist, _ = index.search(xt, 1)
    res = float(np.sqrt(np.sort(dist[:, 0])[:keep_n].mean() / f))
    return {"R": R, "s": s, "t": t, "residual": res, "iterations": it, "converged": converged,
            "on_limit": on_limit, "on_bound": on_bound}


def _starts(x: np.ndarray, y: np.ndarray, limit: float, fixed_scale: bool = False,
            from_site: bool = True) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Identity (the embodiment's wrist site as named; only ``from_site``); the centroids and
    spreads matched; that turned by ±limit/2 about each axis."""
    mx, my = x.reshape(-1, 3).mean(axis=0), y.reshape(-1, 3).mean(axis=0)
    sx = np.sqrt(((x.reshape(-1, 3) - mx) ** 2).sum(axis=1).mean())
    sy = np.sqrt(((y.reshape(-1, 3) - my) ** 2).sum(axis=1).mean())
    s0 = 1.0 if fixed_scale else float(np.clip(sy / max(sx, 1e-9), *SCALE_RANGE))
    out = [(np.eye(3), 1.0, np.zeros(3))] if from_site else []
    out.append((np.eye(3), s0, my - s0 * mx))
    for axis in range(3):
        for sign in (1.0, -1.0):
            v = np.zeros(3)
            v[axis] = sign * limit / 2
            if limit > 0:
                R0 = rotvec_to_matrix(v)
                out.append((R0, s0, my - s0 * R0 @ mx))
    return out


def _flat_index(pts: np.ndarray):
    import faiss

    index = faiss.IndexFlatL2(pts.shape[1])
    index.add(np.ascontiguousarray(pts, np.float32))
    return index


def fit_hand(robot_tips: np.ndarray, pool_tips: np.ndarray, settings: AlignSettings
             ) -> HandAlignment:
    """Fit one hand.

    Parameters
    ----------
    robot_tips : (m, f, 3) the robot's wrist-local fingertips (its f present fingers)
    pool_tips : (n, f, 3) the pool's, same fingers
    """
    m, f = robot_tips.shape[:2]
    few = f <= FEW_TIPS
    limit = math.radians(min(settings.rotation_limit_deg, settings.few_tips_rotation_deg)
                         if few else settings.rotation_limit_deg)
    fixed = few and settings.few_tips_fixed_scale
    pool_flat = np.ascontiguousarray(pool_tips.reshape(len(pool_tips), f * 3), np.float32)
    full = _flat_index(pool_flat)
    # coarse: every start on a small sample; then the two best refined on everything. A
    # gripper's fit starts from the matched centroids only: a start at the named wrist site
    # makes the answer depend on where the file put it, which is what the fit corrects (from
    # a site 8 cm off it settled 16 mm away, at a lower residual and a worse retrieval:
    # docs/benchmarks.md, "A gripper under corrupted retargeting")
    coarse_x = robot_tips[np.linspace(0, m - 1, min(m, 400)).astype(int)]
    coarse_n = np.linspace(0, len(pool_flat) - 1, min(len(pool_flat), 10_000)).astype(int)
    coarse = _flat_index(pool_flat[coarse_n])
    tried = [_icp(coarse_x, coarse, pool_flat[coarse_n], st, 15, settings.tolerance * 10,
                  settings.trim, limit, fixed)
             for st in _starts(robot_tips, pool_tips, limit, fixed, from_site=not few)]
    best = sorted(range(len(tried)), key=lambda i: (tried[i]["residual"], i))[:2]
    fits = [_icp(robot_tips, full, pool_flat, (tried[i]["R"], tried[i]["s"], tried[i]["t"]),
                 settings.iterations, settings.tolerance, settings.trim, limit, fixed)
            for i in best]
    fit = min(fits, key=lambda r: r["residual"])
    before = _icp(robot_tips, full, pool_flat, (np.eye(3), 1.0, np.zeros(3)), 0, 0.0,
                  settings.trim, limit)["residual"]
    R, s, t = fit["R"], fit["s"], fit["t"]
    Q = R.T
    offset = -(Q @ t) / s  # y = sRx + t = s Qᵀ(x − δ)  ⇒  δ = −Q t / s
    return HandAlignment(offset=tuple(float(v) for v in offset),
                         rotation=tuple(float(v) for v in rotvec(Q)), scale=float(s),
                         residual_before=before, residual_after=fit["residual"],
                         iterations=int(fit["iterations"]), converged=bool(fit["converged"]),
                         at_rotation_limit=bool(fit["on_limit"]),
                         at_scale_limit=bool(fit["on_bound"]), frames=int(m),
                         pool_samples=int(len(pool_flat)),
                         few_tips=bool(few and (fixed or settings.few_tips_rotation_deg
                                                < settings.rotation_limit_deg)))


def _robot_states(robot: Store, h: int, fingers: np.ndarray, count: int) -> np.ndarray:
    """(m, f, 3) fingertip states of frames where hand ``h`` is valid, evenly spaced."""
    bit = (LEFT, RIGHT)[h]
    rows = np.flatnonzero(np.asarray(robot.valid) & bit)
    rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), count)).astype(np.int64)]
    tips = np.asarray(robot.action[rows][:, tips_slice(h)], np.float64).reshape(-1, 5, 3)
    return tips[:, fingers]


def _pool_states(pool: Store, h: int, fingers: np.ndarray, count: int, seed: int) -> np.ndarray:
    """(n, f, 3) fingertip states at the start frames of a seeded sample of the pool's samples
    with hand ``h`` valid (the states Stage I indexes)."""
    bit = (LEFT, RIGHT)[h]
    ids = np.flatnonzero(np.asarray(pool.sample_valid) & bit)
    if len(ids) > count:
        ids = np.sort(np.random.default_rng(seed).choice(ids, count, replace=False))
    rows = np.asarray(pool.sample_start)[ids]
    tips = np.asarray(pool.action[rows][:, tips_slice(h)], np.float64).reshape(-1, 5, 3)
    return tips[:, fingers]


def speed_ratio(robot: Store, pool: Store, count: int = 200_000, seed: int = 0) -> float | None:
    """Median wrist translation speed of the pool's moving frames over the robot's (both hands;
    moving: see :data:`MOVING_SHARE`); None if either side has under 100 moving frames."""
    def speeds(store: Store, rows: np.ndarray) -> np.ndarray:
        a = np.asarray(store.action[rows], np.float32)
        v = np.asarray(store.valid[rows])
        out = [np.linalg.norm(a[(v & bit) > 0][:, delta_slice(h)][:, :3], axis=1)
               for h, bit in enumerate((LEFT, RIGHT))]
        s = np.concatenate(out)
        s = s[s > 1e-6]  # held still (or a zero last-frame delta)
        return s[s > MOVING_SHARE * np.percentile(s, 95)] if len(s) else s

    def rows_of(store: Store) -> np.ndarray:
        # every frame (a seeded sample of a large store); last frames have a zero delta
        if store.n_frames <= count:
            return np.arange(store.n_frames)
        return np.sort(np.random.default_rng(seed).choice(store.n_frames, count, replace=False))

    r, p = speeds(robot, rows_of(robot)), speeds(pool, rows_of(pool))
    if len(r) < 100 or len(p) < 100:
        return None
    return float(np.median(p) / np.median(r))


def suggested_time_scales(ratio: float | None, step: float = 1.5) -> tuple[float, ...]:
    """Playback rates for a speed ratio: ``(1.0,)`` below 1.25, else a geometric grid from 1 to
    the ratio (at most ``step`` apart, capped at 4), rounded to 0.05."""
    if ratio is None or ratio < 1.25:
        return (1.0,)
    top = min(float(ratio), 4.0)
    n = 1 + int(math.ceil(math.log(top) / math.log(step)))
    return tuple(dict.fromkeys(round(float(r) * 20) / 20 for r in np.geomspace(1.0, top, n)))


def what_to_check(a: HandAlignment, n_tips: int) -> str:
    """What a fit's problems point to, in the data and in the embodiment file (one sentence
    each): a bound is reached as often because the robot's states are unlike the pool's as
    because the file names the wrong bodies."""
    data, file = [], []
    if a.at_scale_limit:
        data.append("the joint units and each joint's scale/offset (degrees read as radians, "
                    "a gripper opening in mm) and whether the robot's fingertips open and close "
                    "as far as human ones do")
        file.append("that each tip is the fingertip body (or has an offset to it), not a link "
                    "origin at the knuckle")
    if a.at_rotation_limit:
        data.append("whether the robot frames show postures the pool has (a task the pool lacks "
                    "or a robot that barely moves its fingers leaves the rotation free)")
        file.append("the knuckles or frame axes (frame.forward, frame.palm_normal) and which "
                    "jaw or finger is the thumb")
    if not a.converged:
        data.append(f"that the store has enough distinct frames (fitted {a.frames})")
    if a.few_tips:
        data.append(f"that {n_tips} fingertip(s) determine the offset only: the scale is kept "
                    "at 1 and the rotation bounded (AlignSettings.few_tips_*)")
    elif n_tips <= FEW_TIPS:
        data.append(f"that {n_tips} fingertip(s) cannot determine a rotation or a scale (the "
                    "few_tips_* constraints are off)")
    out = "Check in the data: " + "; ".join(data) + "."
    return out + (" Check in the embodiment file: " + "; ".join(file) + "." if file else "")


def fit_alignment(robot: Store, pool: Store, settings: AlignSettings | None = None,
                  pool_checksum: str | None = None) -> Alignment:
    """Fit every hand the robot has against ``pool`` (see the module docstring).

    Raises
    ------
    SimdexError
        The pool has no samples of a hand the robot has, or the robot store no valid frame.

    A fit that does not converge, or that presses against the rotation or scale bound, is
    kept and logged as a warning with its residuals.
    """
    settings = settings or AlignSettings()
    if pool_checksum is None:
        from simdex.store import store_checksum

        pool_checksum = store_checksum(pool)
    fingers = finger_set(robot)
    hands: dict[str, HandAlignment] = {}
    rv = np.asarray(robot.valid)
    for h, (side, bit) in enumerate(zip(HANDS, (LEFT, RIGHT), strict=True)):
        if not (rv & bit).any():
            continue
        if not (np.asarray(pool.sample_valid) & bit).any():
            raise SimdexError(f"{pool.path}: the pool has no sample with a valid {side} hand; "
                              f"the robot {robot.path} has one, so it cannot be aligned (build "
                              "the pool from episodes that track that hand)")
        x = _robot_states(robot, h, fingers[h], settings.robot_frames)
        y = _pool_states(pool, h, fingers[h], settings.pool_samples, settings.seed)
        a = fit_hand(x, y, settings)
        hands[side] = a
        msg = (f"{side} hand: offset {np.round(np.asarray(a.offset) * 100, 2).tolist()} cm, "
               f"rotation {a.rotation_deg:.1f}°, scale {a.scale:.3f}; fingertip residual "
               f"{a.residual_before * 1000:.1f} → {a.residual_after * 1000:.1f} mm")
        problems = a.problems()
        if problems:
            log.warning("alignment of %s to %s: %s %s; the transform is kept. %s", robot.path,
                        pool.path, msg, " and ".join(problems), what_to_check(a, int(x.shape[1])))
        else:
            log.info("alignment: %s", msg)
    if not hands:
        raise SimdexError(f"{robot.path}: no frame with a valid hand to align")
    ratio = speed_ratio(robot, pool, seed=settings.seed)
    return Alignment(hands, ratio, {"path": str(pool.path.resolve()), "sha256": pool_checksum},
                     asdict(settings))


def aligned_view(store: Store, alignment: Alignment):
    """A copy of ``store`` (same class, path and manifest) whose ``action`` and ``wrist`` are
    the aligned arrays, held in memory; what the cascade reads."""
    import copy

    view = copy.copy(store)
    view.action, view.wrist = alignment.apply(store.action, store.wrist, store.mask)
    return view


def align(robot, pool, settings: AlignSettings | None = None, reuse: bool = False
          ) -> Alignment:
    """Fit ``robot`` (a robot store or its path) to ``pool`` and record the result in the robot
    store's manifest (replacing an earlier fit, with a warning); returns the alignment.

    ``reuse`` keeps an earlier fit to the same pool with the same settings instead (the fit is
    deterministic, so it would come out the same)."""
    from simdex.pool import Pool
    from simdex.robot.store import RobotStore
    from simdex.store import store_checksum

    robot = robot if isinstance(robot, Store) else RobotStore.open(robot)
    pool = pool if isinstance(pool, Store) else Pool.open(pool)
    settings = settings or AlignSettings()
    checksum = store_checksum(pool)
    old = robot.alignment
    if (reuse and old is not None and old.pool.get("sha256") == checksum
            and old.settings == asdict(settings)):
        log.info("%s: already aligned to %s with these settings", robot.path, pool.path)
        return old
    alignment = fit_alignment(robot, pool, settings, pool_checksum=checksum)
    robot.set_alignment(alignment)
    return alignment
