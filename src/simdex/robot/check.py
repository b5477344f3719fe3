"""``simdex robot check``: is an embodiment's hand where simdex thinks it is?

    >>> r = check_embodiment("g1_inspire", dataset="data/g1_inspire_pick_bottle")  # doctest: +SKIP
    >>> r.ok, [f.code for f in r.findings]                                          # doctest: +SKIP

Per hand, at the model's rest pose (:func:`simdex.robot.kinematics.rest_qpos`, couplings
applied), :func:`check_embodiment` runs the wrist-frame checks the import runs
(:func:`simdex.robot.embodiment.check_frame`), reads the knuckles and fingertips and expresses
them in the canonical wrist frame. With a dataset it lays each mapped joint beside its limits and
the range its feature takes in the data; with a pool it measures the human wrist-to-tip range
there instead of using :data:`HUMAN_TIP_RANGE`. :func:`simdex.robot.check_plot.plot_check` draws
the skeletons to a PNG.

Findings are *errors* (the embodiment or dataset cannot give meaningful fingertips) or *warnings*
(something to check by eye); each names what to check. Their codes:

- errors: ``load`` (the file or model does not load, a name it lacks), ``degenerate_frame``
  (coincident or collinear knuckles), ``wrist_on_knuckle_row``, ``dataset`` (unreadable),
  ``missing_feature``, ``index_out_of_range`` (an index beyond a feature's width), ``degrees``
  (angles stored in degrees where the model expects radians);
- warnings: ``tip_distance`` (a rest-pose fingertip far outside the human range),
  ``outside_limits`` (dataset values outside a joint's limits: units or indices),
  ``tip_behind_wrist`` and ``thumb_side`` (from the frame checks), ``no_model`` (a ``poses``
  embodiment: no rest pose).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from simdex.errors import SimdexError
from simdex.layout import FINGERS, HANDS
from simdex.robot.embodiment import Embodiment, Hand

log = logging.getLogger(__name__)

HUMAN_TIP_RANGE = (0.086, 0.196)
"""Human wrist-to-tip distance (metres): :func:`human_tip_range` of a pool of the bundled
``data/egodex_sample`` (13 episodes, 1,698 frames, both hands, every finger); used when no pool
is given."""
TIP_FAR = (0.6, 1.5)
"""A rest-pose tip is "far outside" the human range below ``0.6 × low`` or above ``1.5 × high``."""
LIMIT_TOL = 0.05
"""Values within this fraction of a joint's span (plus 0.01) outside its limits count as inside
(calibration offsets, interpolation)."""
OUTSIDE_FRAC = 0.01
"""Warn when more than this fraction of a joint's frames fall outside its limits."""
MAX_EPISODES = 20
"""Episodes read from the dataset (evenly spread) for the value ranges."""


@dataclass(frozen=True)
class Finding:
    """One result of a check: ``severity`` "error" or "warn", a stable ``code``, the hand (or
    "" for the whole embodiment) and a one-line ``message`` saying what to check."""

    severity: str
    code: str
    hand: str
    message: str


@dataclass
class JointRow:
    """One mapped joint: ``joint = feature[index] * scale + offset``, its model limits
    (radians or metres; None when unlimited) and the range it takes in the dataset (model
    units; None without a dataset)."""

    joint: str
    feature: str
    index: int
    scale: float
    offset: float
    kind: str                       # "hinge" or "slide"
    lower: float | None
    upper: float | None
    data_min: float | None = None
    data_max: float | None = None
    outside: float | None = None    # fraction of frames outside the limits


@dataclass
class HandReport:
    """One hand at the rest pose, in the canonical wrist frame (metres; x toward the middle
    knuckle, y out of the palm, z toward the index side). Points are None when the frame is
    degenerate (only ``knuckles_native`` is then meaningful)."""

    side: str
    knuckles_native: dict[str, list[float]]
    axes: list[list[float]] | None = None      # native-to-canonical M (3, 3)
    knuckles: dict[str, list[float]] | None = None
    tips: dict[str, list[float]] | None = None
    tip_distance: dict[str, float] | None = None
    wrist_to_row: float | None = None
    joints: list[JointRow] = field(default_factory=list)


@dataclass
class CheckResult:
    """What :func:`check_embodiment` found. ``ok`` is False when any finding is an error."""

    embodiment: str
    path: str
    findings: list[Finding] = field(default_factory=list)
    hands: dict[str, HandReport] = field(default_factory=dict)
    human_tip_range: tuple[float, float] = HUMAN_TIP_RANGE
    human_range_source: str = "bundled egodex_sample (built in)"
    dataset: str = ""
    episodes_read: list[int] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    png: str = ""

    @property
    def ok(self) -> bool:
        return not any(f.severity == "error" for f in self.findings)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "warn"]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d

    def _add(self, severity: str, code: str, hand: str, message: str) -> None:
        self.findings.append(Finding(severity, code, hand, message))


# ---------------------------------------------------------------------------------------------
# The model.


def points(fk, hand: Hand) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Knuckles and fingertips of ``hand`` in its native wrist frame (metres, each (3,)) at the
    pose ``fk.data`` holds (:func:`set_pose` first)."""
    from simdex.representation import se3_inverse

    # ForwardKinematics resolves names and offsets: the check reads the points the import reads
    inv = se3_inverse(fk._pose(fk._resolve(hand.wrist, f"hands.{hand.side}.wrist")))

    def local(ref, where):
        return (inv @ fk._pose(fk._resolve(ref, where))[:, 3])[:3]

    kn = {k: local(r, f"hands.{hand.side}.knuckles.{k}") for k, r in hand.knuckles.items()}
    tips = {f: local(r, f"hands.{hand.side}.tips.{f}") for f, r in hand.tips.items()}
    return kn, tips


def set_pose(fk, adr: np.ndarray | None = None, q: np.ndarray | None = None) -> None:
    """Put ``fk``'s model at the rest pose, with joints ``adr`` set to ``q`` (k,) if given."""
    import mujoco

    fk.data.qpos[:] = fk.q_rest
    if adr is not None:
        fk.data.qpos[adr] = q
    fk._apply_couplings()
    mujoco.mj_kinematics(fk.model, fk.data)


def _joint_rows(fk, hand: Hand) -> list[JointRow]:
    import mujoco

    rows = []
    for j in hand.joints:
        jid = mujoco.mj_name2id(fk.model, mujoco.mjtObj.mjOBJ_JOINT, j.joint)
        limited = bool(fk.model.jnt_limited[jid])
        lo, hi = (float(v) for v in fk.model.jnt_range[jid])
        kind = "slide" if int(fk.model.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_SLIDE) \
            else "hinge"
        rows.append(JointRow(j.joint, j.feature, j.index, j.scale, j.offset, kind,
                             lo if limited else None, hi if limited else None))
    return rows


# ---------------------------------------------------------------------------------------------
# The dataset.


def _widths(ds) -> dict[str, int]:
    """Width of every numeric feature ``info.json`` declares (its shape's product)."""
    out = {}
    for name, f in ds.features.items():
        shape = f.get("shape") if isinstance(f, dict) else None
        if f.get("dtype") in ("video", "image", "string") or not isinstance(shape, list):
            continue
        out[name] = int(np.prod(shape)) if shape else 1
    return out


def _check_widths(emb: Embodiment, widths: dict[str, int], res: CheckResult, where: str) -> bool:
    """Every feature the embodiment reads exists and is wide enough; False on an error."""
    ok = True
    uses = emb.reads()  # (what, feature, index) of every column read, as the import checks
    missing = sorted({f for _, f, _ in uses if f not in widths})
    for f in missing:
        ok = False
        res._add("error", "missing_feature", "", f"{where}: the embodiment reads feature {f!r}, "
                 f"which the dataset lacks (features: {', '.join(sorted(widths))})")
    for what, f, i in uses:
        if f in widths and i >= widths[f]:
            ok = False
            res._add("error", "index_out_of_range", "", f"{what} reads {f}[{i}], but {f!r} has "
                     f"width {widths[f]} (indices 0-{widths[f] - 1}): check the index")
    return ok


def _episodes(ds, max_episodes: int) -> list[int]:
    ids = [e.index for e in ds.episodes]
    if len(ids) <= max_episodes:
        return ids
    pick = np.linspace(0, len(ids) - 1, max_episodes).round().astype(int)
    return [ids[k] for k in dict.fromkeys(pick.tolist())]


def _read(ds, emb: Embodiment, episodes: list[int]) -> dict[str, np.ndarray]:
    """The embodiment's features over ``episodes``, concatenated: name -> (n, dim) float64."""
    from simdex.sources.lerobot import feature_array

    feats = sorted(emb.features())
    parts: dict[str, list[np.ndarray]] = {f: [] for f in feats}
    for i in episodes:
        table = ds.episode_table(i)
        for f in feats:
            parts[f].append(feature_array(table, f, f"{ds.root}: episode {i}"))
    return {f: np.concatenate(p) for f, p in parts.items()}


def _outside(q: np.ndarray, lo: float, hi: float) -> float:
    tol = LIMIT_TOL * (hi - lo) + 0.01
    return float(((q < lo - tol) | (q > hi + tol)).mean()) if len(q) else 0.0


def _check_limits(emb: Embodiment, res: CheckResult, cols: dict[str, np.ndarray],
                  model) -> None:
    """Fill each joint row's data range; errors for angles in degrees, warnings for values
    outside the limits, on every column :func:`simdex.robot.limits.joint_checks` reads (the
    hand joint maps and the robot-dims target paired with them). Columns past the import's
    margin (:func:`simdex.robot.limits.joint_limit_violations`) are named as frames
    ``robot import`` will mark invalid."""
    from dataclasses import replace

    from simdex.robot.limits import joint_checks, joint_limit_violations

    found, _ = joint_limit_violations(emb, cols, model)
    at_import = {(v.feature, v.index): v for v in found}
    n = len(next(iter(cols.values())))
    checked: list[tuple[str, JointRow]] = []
    for side, rep in res.hands.items():
        checked += [(side, row) for row in rep.joints]
    by_joint = {row.joint: (side, row) for side, row in checked}
    table = {(row.feature, row.index) for _, row in checked}
    for c in joint_checks(emb):  # the target's columns of the mapped joints: not in the table
        if (c.feature, c.index) not in table and c.joint in by_joint:
            side, row = by_joint[c.joint]
            checked.append((side, replace(row, feature=c.feature, index=c.index)))
    degrees: dict[tuple[str, str], list[str]] = {}
    for side, row in checked:
        v = cols[row.feature][:, row.index]
        q = v * row.scale + row.offset
        row.data_min, row.data_max = float(np.nanmin(q)), float(np.nanmax(q))
        if row.lower is None:
            continue
        row.outside = _outside(q, row.lower, row.upper)
        if row.outside <= OUTSIDE_FRAC:
            continue
        # in degrees: beyond any revolute turn, yet inside the limits once read as degrees
        q_deg = v * np.pi / 180 * row.scale + row.offset
        if (row.kind == "hinge" and np.abs(v * row.scale).max() > 2 * np.pi
                and _outside(q_deg, row.lower, row.upper) <= OUTSIDE_FRAC):
            degrees.setdefault((side, row.feature), []).append(row.joint)
            continue
        imp = at_import.get((row.feature, row.index))
        res._add("warn", "outside_limits", side,
                 f"joint {row.joint} = {row.feature}[{row.index}] * {row.scale:g} + "
                 f"{row.offset:g} spans [{row.data_min:.3g}, {row.data_max:.3g}] in the "
                 f"dataset, {row.outside:.0%} of frames outside its limits "
                 f"[{row.lower:.3g}, {row.upper:.3g}]: check the units (scale, offset) and "
                 "the index" + (f"; {imp.n_frames} of the {n} frames read are beyond the "
                                f"import's margin ({imp.margin:.3g}), which robot import marks "
                                "invalid" if imp else ""))
    for (side, feat), joints in degrees.items():
        res._add("error", "degrees", side,
                 f"{len(joints)} joint(s) read from {feat!r} ({', '.join(joints)}) take values "
                 "beyond 2π that fit their limits once read as degrees (×π/180 ≈ 1/57.3): the "
                 "dataset stores degrees where the model expects radians; multiply each joint's "
                 "scale by 0.0174533")


def _check_tips(res: CheckResult) -> None:
    lo, hi = res.human_tip_range
    for side, rep in res.hands.items():
        if rep.tip_distance is None:
            continue
        far = {f: d for f, d in rep.tip_distance.items()
               if not TIP_FAR[0] * lo <= d <= TIP_FAR[1] * hi}
        if far:
            res._add("warn", "tip_distance", side,
                     f"wrist-to-tip {', '.join(f'{f} {d * 100:.1f} cm' for f, d in far.items())} "
                     f"at rest, far from the human {lo * 100:.1f}-{hi * 100:.1f} cm: check the "
                     "wrist body, the tip bodies and their offsets (metres, in the tip body's "
                     "frame)")


def human_tip_range(pool) -> tuple[float, float]:
    """Human wrist-to-tip range (metres): the 0.5th and 99.5th percentiles over every valid
    frame and finger of ``pool`` (a :class:`simdex.pool.Pool`)."""
    from simdex.layout import tips_slice

    d = []
    valid = np.asarray(pool.valid)
    for h, bit in enumerate((1, 2)):
        rows = np.flatnonzero(valid & bit)
        if len(rows):
            t = np.asarray(pool.action[rows][:, tips_slice(h)], np.float32).reshape(-1, 5, 3)
            d.append(np.linalg.norm(t, axis=-1).ravel())
    if not d:
        raise SimdexError(f"{pool.path}: no frame with a valid hand to measure")
    lo, hi = np.percentile(np.concatenate(d), [0.5, 99.5])
    return float(lo), float(hi)


# ---------------------------------------------------------------------------------------------
# The check.


def check_embodiment(embodiment: str | Path, dataset: str | Path | None = None,
                     pool: str | Path | None = None, out: str | Path | None = None,
                     max_episodes: int = MAX_EPISODES) -> CheckResult:
    """Check an embodiment (and, optionally, a dataset read through it).

    Parameters
    ----------
    embodiment : built-in name or TOML file
    dataset : LeRobot dataset root; adds the feature-width, units and limit checks
    pool : pool store; its human hands give the wrist-to-tip range and the PNG's human hand
    out : PNG path for :func:`plot_check` (the rest pose, a few dataset frames, the human)
    max_episodes : episodes read from the dataset (evenly spread)

    Returns
    -------
    CheckResult
        Never raises for a broken embodiment or dataset: a file that does not load is an
        error finding ("load", "dataset") naming it.
    """
    res = CheckResult(str(embodiment), "")
    try:
        emb = Embodiment.load(embodiment)
    except SimdexError as e:
        res._add("error", "load", "", str(e))
        return res
    res.embodiment, res.path = emb.name, str(emb.path)
    if emb.kinematics != "mujoco":
        from simdex.robot.embodiment import check_frame

        res._add("warn", "no_model", "", "kinematics = 'poses': the wrists and tips come from "
                 "the data, so there is no rest pose to check; only constant knuckles and the "
                 "dataset are checked")
        res.findings += [Finding(f.severity, f.code, f.hand, f.message) for f in check_frame(emb)]
        fk = None
    else:
        fk = _model(emb, res)
        if fk is None:
            return res
    if pool is not None:
        from simdex.pool import Pool

        p = Pool.open(pool)
        res.human_tip_range, res.human_range_source = human_tip_range(p), str(pool)
    _check_tips(res)
    cols = None
    if dataset is not None:
        cols = _dataset_checks(emb, res, fk, dataset, max_episodes)
    if out is not None:
        from simdex.robot.check_plot import plot_check

        res.png = str(plot_check(res, emb, fk, cols, pool, out))
    return res


def _model(emb: Embodiment, res: CheckResult):
    """The embodiment's FK with every hand's rest pose filled in ``res`` and the wrist-frame
    findings of :func:`simdex.robot.embodiment.check_frame` added, or None (with an error
    finding) when the model does not load."""
    from simdex.robot.embodiment import check_frame
    from simdex.robot.kinematics import ForwardKinematics, hand_axes

    try:  # check=False: a broken frame is this verb's to report, not to raise (nor to warn of)
        with np.errstate(invalid="ignore", divide="ignore"):
            fk = ForwardKinematics(emb, check=False)
    except SimdexError as e:
        res._add("error", "load", "", str(e))
        return None
    findings = check_frame(emb, fk)
    res.findings += [Finding(f.severity, f.code, f.hand, f.message) for f in findings]
    broken = {f.hand for f in findings if f.severity == "error"}
    for side in HANDS:
        hand = emb.hands.get(side)
        if hand is None:
            continue
        kn, tips, R = fk.rest_points(hand)
        rep = HandReport(side, {k: v.round(5).tolist() for k, v in kn.items()},
                         joints=_joint_rows(fk, hand))
        res.hands[side] = rep
        if side in broken:
            continue
        M = hand_axes(hand, kn, R)
        rep.axes = M.round(6).tolist()
        # M is orthogonal (det ±1): canonical coordinates of a native point p are Mᵀp
        rep.knuckles = {k: (M.T @ v).round(5).tolist() for k, v in kn.items()}
        rep.tips = {f: (M.T @ tips[f]).round(5).tolist() for f in FINGERS if f in tips}
        rep.tip_distance = {f: round(float(np.linalg.norm(tips[f])), 5)
                            for f in FINGERS if f in tips}
        side_k = hand.side_knuckle if hand.frame is None else None
        if side_k:
            i, li = kn["index"], kn[side_k]
            rep.wrist_to_row = round(float(np.linalg.norm(np.cross(i, i - li))
                                           / np.linalg.norm(i - li)), 5)
    return fk


def _dataset_checks(emb: Embodiment, res: CheckResult, fk, dataset: str | Path,
                    max_episodes: int) -> dict[str, np.ndarray] | None:
    from simdex.sources.lerobot import LeRobotDataset

    try:
        ds = LeRobotDataset.open(dataset)
    except SimdexError as e:
        res._add("error", "dataset", "", str(e))
        return None
    res.dataset = str(ds.root)
    if not _check_widths(emb, _widths(ds), res, str(ds.root)):
        return None
    res.episodes_read = _episodes(ds, max_episodes)
    try:
        cols = _read(ds, emb, res.episodes_read)
        res.episode_lengths = [ds.episode(i).length for i in res.episodes_read]
    except SimdexError as e:
        res._add("error", "dataset", "", str(e))
        return None
    try:  # the data may disagree with info.json
        emb.check_widths({f: a.shape[1] for f, a in cols.items()}, f"{ds.root} (data files)")
    except SimdexError as e:
        res._add("error", "index_out_of_range", "", str(e))
        return None
    if res.hands and fk is not None:
        _check_limits(emb, res, cols, fk.model)
    return cols
