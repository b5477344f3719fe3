"""EgoDex episodes (Apple's egocentric hand-tracking HDF5) → :class:`simdex.store.EpisodeRecord`.

The steps follow SiMDex §3.1 ("Sources"), in this order:

1. :func:`read_raw` reads the joints simdex uses, the confidences (or notes they are missing) and
   the file attributes, and checks them (missing joint, NaN/inf, non-orthonormal rotations).
2. Validity per hand and frame from the confidences (:class:`EgoDexConfig` thresholds).
3. A body-centred frame from ``hip`` (gravity-aligned: +Y is world up; heading from the hip's +Z
   projected on the floor; smoothed), which removes ego-motion from the wrist trajectories.
4. A velocity filter that invalidates tracking glitches.
5. Savitzky–Golay smoothing of positions and of rotations (as unit quaternions), within each
   contiguous run of valid frames so that lost-tracking frames never leak into valid ones.
6. :func:`simdex.representation.retarget` with the fixed EgoDex wrist axes :data:`EGODEX_AXES`.

Format facts (checked on real files) are in ``docs/formats.md`` and the EgoDex format notes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from simdex.errors import InputError
from simdex.representation import (
    canonical_axes,
    orthonormality_error,
    quat_from_matrix,
    retarget,
    se3_inverse,
)
from simdex.store import LEFT, RIGHT, EpisodeRecord

SIDES = ("left", "right")
TIP_JOINTS = ("ThumbTip", "IndexFingerTip", "MiddleFingerTip", "RingFingerTip", "LittleFingerTip")
JOINTS: tuple[str, ...] = ("hip",) + tuple(
    f"{s}{j}" for s in SIDES for j in ("Hand",) + TIP_JOINTS
)
"""Joints simdex reads (plus ``camera``, optional)."""

CONF_UNKNOWN = 4
"""Validity bit set on frames of an episode without a ``confidences`` group."""

DEFAULT_INTRINSIC = np.array([[736.6339, 0, 960], [0, 736.6339, 540], [0, 0, 1]], np.float32)

# Knuckles in each native wrist frame, the mean over confident frames of the 13 real episodes
# with confidences (docs/formats.md). They fix the native → canonical wrist axes.
_KNUCKLES = {
    "left": dict(middle=(0.087, -0.002, -0.008), index=(0.088, -0.001, -0.028),
                 little=(0.078, 0.002, 0.030)),
    "right": dict(middle=(-0.087, 0.002, 0.008), index=(-0.088, 0.001, 0.028),
                  little=(-0.078, -0.002, -0.030)),
}
EGODEX_AXES = np.stack([
    canonical_axes(_KNUCKLES[s]["middle"], _KNUCKLES[s]["index"], _KNUCKLES[s]["little"], s)
    for s in SIDES
])
"""(2, 3, 3): native EgoDex wrist frame → canonical frame, left (det −1) and right."""


@dataclass(frozen=True)
class EgoDexConfig:
    """Quality settings. Defaults were chosen by looking at the 13 real episodes.

    Attributes
    ----------
    wrist_conf : float
        Minimum wrist confidence. Tracked wrists read 0.8–1.0 on real files; a lost hand reads 0
        (``sort_beads/9``, left) or drops below 0.4 (``open_close/2``).
    tip_conf : float
        Minimum *mean* confidence of the five fingertips. Real fingertips sit at 0.25–0.8 and fall
        to ~0.06 when the hand is occluded, so a low bar keeps ordinary frames.
    max_wrist_speed : float
        m/s; faster wrist steps are glitches (real motions peak below 1 m/s).
    max_tip_speed : float
        m/s of a fingertip relative to its wrist.
    smooth_window : int
        Savitzky–Golay window in frames (odd); runs shorter than it are left unsmoothed.
    smooth_order : int
    max_rotation_error : float
        Largest ``|RᵀR − I|`` accepted in a wrist or hip rotation before the file is rejected.
    """

    wrist_conf: float = 0.5
    tip_conf: float = 0.1
    max_wrist_speed: float = 3.0
    max_tip_speed: float = 2.0
    smooth_window: int = 7
    smooth_order: int = 2
    max_rotation_error: float = 0.05

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RawEpisode:
    """The parts of one EgoDex file simdex uses, before any processing.

    Attributes
    ----------
    path : str                                  relative to the source root
    transforms : dict of name -> float32 (n, 4, 4), joint-to-world
    confidences : dict of name -> float32 (n,), or None when the file has no confidences
    attrs : dict                                file attributes (str, bool, float, list[str])
    video : str                                 the ``.mp4`` beside it, relative; "" if none
    intrinsic : float32 (3, 3) or None
    """

    path: str
    transforms: dict[str, np.ndarray]
    confidences: dict[str, np.ndarray] | None
    attrs: dict[str, Any]
    video: str = ""
    intrinsic: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.transforms["hip"])


POSITION_BOUND_M = 100.0
"""Largest |coordinate| (metres, ARKit world frame) of a tracked joint. A frame with a joint
beyond it, or non-finite, is a tracking failure: that hand (for the hip: both) is invalid there."""


def _attr(v: Any) -> Any:
    """A file attribute as JSON-able data (str, number, bool, list); opaque or compound values
    become a short description instead of failing the episode."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.void):
        return f"<opaque attribute, {v.nbytes} bytes>"
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "biufSUO":
            return f"<{v.dtype} attribute, shape {v.shape}>"
        return [_attr(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        return _attr(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, str | int | float | bool) or v is None:
        return v
    if isinstance(v, list | tuple):
        return [_attr(x) for x in v]
    return f"<{type(v).__name__} attribute>"


def _read_all(f, group: str, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Datasets ``group/name`` that exist, as float32 arrays.

    Uses h5py's low-level dataset API: a pool build reads ~30 small datasets per file, and the
    high-level object lookups cost more than the reads themselves.
    """
    import h5py

    out = {}
    for name in names:
        try:
            dsid = h5py.h5d.open(f.id, f"{group}/{name}".encode())
        except KeyError:
            continue
        arr = np.empty(dsid.shape, dtype=np.float32)
        dsid.read(h5py.h5s.ALL, h5py.h5s.ALL, arr)
        out[name] = arr
    return out


def read_raw(path: Path, root: Path) -> RawEpisode:
    """Read one ``N.hdf5`` (and note its ``N.mp4``); raises :class:`InputError` if unusable."""
    import h5py

    path, root = Path(path), Path(root)
    rel = str(path.relative_to(root)) if path.is_relative_to(root) else str(path)
    try:
        with h5py.File(path, "r") as f:
            if "transforms" not in f:
                raise InputError(rel, "no 'transforms' group")
            transforms = _read_all(f, "transforms", JOINTS + ("camera",))
            missing = [j for j in JOINTS if j not in transforms]
            if missing:
                raise InputError(rel, f"missing joint(s) {', '.join(missing)} in transforms/")
            n = transforms["hip"].shape[0] if transforms["hip"].ndim == 3 else -1
            for j, T in transforms.items():
                if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] != n:
                    want = f"({n}, 4, 4)" if n >= 0 else "(n, 4, 4)"
                    raise InputError(rel, f"transforms/{j} has shape {T.shape}, expected {want}")
            if n == 0:
                raise InputError(rel, "0 frames")
            conf = _read_all(f, "confidences", JOINTS) if "confidences" in f else None
            intr = None
            if "camera" in f and "intrinsic" in f["camera"]:
                intr = np.asarray(f["camera/intrinsic"][()], dtype=np.float32)
            attrs = {k: _attr(v) for k, v in f.attrs.items()}
    except InputError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as e:
        raise InputError(rel, f"unreadable HDF5 ({type(e).__name__}: {e})") from None
    mp4 = path.with_suffix(".mp4")
    video = ""
    if mp4.exists():
        video = str(mp4.relative_to(root)) if mp4.is_relative_to(root) else str(mp4)
    if intr is None or intr.shape != (3, 3):
        intr = DEFAULT_INTRINSIC.copy()  # some downloads hold an empty (0, 3) array
    return RawEpisode(rel, transforms, conf, attrs, video, intr)


def instruction_of(attrs: dict[str, Any]) -> str:
    """The instruction: ``llm_description`` or, for reversible tasks, the one picked by
    ``which_llm_description`` (the string '1' or '2'; absent in older downloads)."""
    text = attrs.get("llm_description", "")
    if attrs.get("llm_type") == "reversible" and str(attrs.get("which_llm_description")) == "2":
        text = attrs.get("llm_description2", "")
    text = str(text or "").strip()
    return "" if text == "None" else text


def _untracked(raw: RawEpisode) -> dict[str, np.ndarray]:
    """Per joint, the frames ``(n,)`` whose transform is non-finite or beyond
    :data:`POSITION_BOUND_M`; those transforms are replaced, in place, by the nearest good
    frame's, so that the later maths stays finite (the frames are made invalid)."""
    out = {}
    for j, T in raw.transforms.items():
        bad = ~np.isfinite(T).all(axis=(1, 2))
        bad |= np.abs(np.nan_to_num(T[:, :3, 3], posinf=np.inf)).max(axis=1) > POSITION_BOUND_M
        if bad.any():
            good = np.flatnonzero(~bad)
            if len(good) == 0:
                raise InputError(raw.path, f"transforms/{j} is non-finite or beyond "
                                           f"{POSITION_BOUND_M:g} m in every frame")
            idx = np.flatnonzero(bad)
            near = good[np.clip(np.searchsorted(good, idx), 0, len(good) - 1)]
            T[idx] = T[near]
            out[j] = bad
    return out


def _check(raw: RawEpisode, cfg: EgoDexConfig) -> int:
    n = raw.n_frames
    for j, T in raw.transforms.items():
        if j != "camera" and (j == "hip" or j.endswith("Hand")):
            err = orthonormality_error(T[:, :3, :3])
            if err.max() > cfg.max_rotation_error:
                raise InputError(raw.path, f"transforms/{j} is not a rotation in frame "
                                           f"{int(err.argmax())} (|RᵀR−I| = {err.max():.3g})")
    if raw.confidences is not None:
        for j, c in raw.confidences.items():
            if c.shape != (n,):
                raise InputError(raw.path, f"confidences/{j} has shape {c.shape}, "
                                           f"expected ({n},)")
            bad = ~np.isfinite(c) | (c < -1e-3) | (c > 1 + 1e-3)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise InputError(raw.path, f"confidences/{j} = {c[i]:g} in frame {i}, "
                                           "expected a value in [0, 1]")
    return n


def body_frames(hip: np.ndarray, cfg: EgoDexConfig) -> np.ndarray:
    """Gravity-aligned body frames ``(n, 4, 4)`` (body-to-world) from hip poses ``(n, 4, 4)``.

    Axes: +Y world up, +Z the hip's forward direction projected on the floor, +X = Y × Z (the
    subject's left); origin at the hip. Position and heading are smoothed.
    """
    n = len(hip)
    fwd = hip[:, :3, 2].astype(np.float64)
    heading = np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2]))
    pos = hip[:, :3, 3].astype(np.float64)
    if n >= cfg.smooth_window:
        hp = savgol(np.column_stack([heading, pos]), cfg.smooth_window, cfg.smooth_order)
        heading, pos = hp[:, 0], hp[:, 1:]
    z = np.stack([np.sin(heading), np.zeros(n), np.cos(heading)], axis=1)
    y = np.broadcast_to([0.0, 1.0, 0.0], (n, 3))
    x = np.cross(y, z)
    B = np.zeros((n, 4, 4))
    B[:, :3, 0], B[:, :3, 1], B[:, :3, 2], B[:, :3, 3], B[:, 3, 3] = x, y, z, pos, 1
    return B


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open [a, b) runs of True in a boolean array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


@functools.lru_cache(maxsize=8)
def _savgol_matrices(w: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky–Golay as linear maps: interior weights ``(w,)`` and the edge fits
    ``(h, w)`` for the first and last ``h = w // 2`` samples (scipy's ``mode='interp'``)."""
    t = np.arange(w, dtype=np.float64)
    V = np.vander(t, k + 1, increasing=True)
    H = V @ np.linalg.pinv(V)  # least-squares polynomial fit, evaluated at every sample
    h = w // 2
    return H[h], H[:h], H[w - h:]


def savgol(x: np.ndarray, w: int, k: int) -> np.ndarray:
    """Savitzky–Golay smoothing of ``x`` ``(m, c)`` along axis 0 (``m ≥ w``), all columns at once.

    Matches ``scipy.signal.savgol_filter(x, w, k, axis=0)`` (``mode='interp'``) to rounding, at a
    fraction of its cost for the short runs typical of hand tracking.
    """
    mid, first, last = _savgol_matrices(w, k)
    h = w // 2
    out = np.empty_like(x, dtype=np.float64)
    win = np.lib.stride_tricks.sliding_window_view(x, w, axis=0)  # (m - w + 1, c, w)
    out[h:len(x) - h] = win @ mid
    out[:h] = first @ x[:w]
    out[len(x) - h:] = last @ x[-w:]
    return out


def _smooth_hand(R: np.ndarray, o: np.ndarray, tips: np.ndarray, ok: np.ndarray,
                 cfg: EgoDexConfig) -> None:
    """Savitzky–Golay smoothing in place, within runs of valid frames ``ok``.

    Rotations are smoothed as sign-aligned unit quaternions, then renormalised. Position, the
    five fingertips and the quaternion (22 columns) are filtered in one pass per run.
    """
    w, k = cfg.smooth_window, cfg.smooth_order
    runs = [(a, b) for a, b in _runs(ok) if b - a >= w]
    if not runs:
        return
    n = len(o)
    q = quat_from_matrix(R)
    cols = np.concatenate([o, tips.reshape(n, 15), q], axis=1)
    touched = np.zeros(n, dtype=bool)
    for a, b in runs:
        qa = cols[a:b, 18:]
        flip = np.cumprod(np.where(np.sum(qa[1:] * qa[:-1], axis=1) < 0, -1.0, 1.0))
        qa[1:] *= flip[:, None]
        cols[a:b] = savgol(cols[a:b], w, k)
        touched[a:b] = True
    o[touched] = cols[touched, :3]
    tips[touched] = cols[touched, 3:18].reshape(-1, 5, 3)
    qs = cols[touched, 18:]
    R[touched] = Rotation.from_quat(qs / np.linalg.norm(qs, axis=1, keepdims=True)).as_matrix()


def _validity(raw: RawEpisode, side: str, cfg: EgoDexConfig) -> np.ndarray:
    n = raw.n_frames
    if raw.confidences is None:
        return np.ones(n, dtype=bool)
    c = raw.confidences
    wrist = c.get(f"{side}Hand", np.zeros(n, np.float32))
    tips = np.stack([c.get(f"{side}{t}", np.zeros(n, np.float32)) for t in TIP_JOINTS])
    return (wrist >= cfg.wrist_conf) & (tips.mean(axis=0) >= cfg.tip_conf)


def _speed_ok(o: np.ndarray, tips_local: np.ndarray, cfg: EgoDexConfig) -> np.ndarray:
    """False on frames entering or leaving a step faster than the configured limits."""
    n = len(o)
    ok = np.ones(n, dtype=bool)
    if n < 2:
        return ok
    v_w = np.linalg.norm(np.diff(o, axis=0), axis=1) * 30.0
    v_t = np.linalg.norm(np.diff(tips_local, axis=0), axis=2).max(axis=1) * 30.0
    fast = (v_w > cfg.max_wrist_speed) | (v_t > cfg.max_tip_speed)
    ok[:-1] &= ~fast
    ok[1:] &= ~fast
    return ok


def process_episode(raw: RawEpisode, config: EgoDexConfig | None = None) -> EpisodeRecord:
    """Run steps 2–6 of the module docstring on one raw episode.

    Returns
    -------
    EpisodeRecord with ``action`` (n, 42), ``valid`` (n,) bits and ``wrist`` (n, 2, 3, 4) in the
    body frame. Raises :class:`InputError` for an unusable file.
    """
    cfg = config or EgoDexConfig()
    untracked = _untracked(raw)
    n = _check(raw, cfg)
    instruction = instruction_of(raw.attrs)
    if not instruction:
        raise InputError(raw.path, "empty instruction (llm_description)")
    B_inv = se3_inverse(body_frames(raw.transforms["hip"], cfg))
    wrist = np.zeros((n, 2, 4, 4))
    tips = np.zeros((n, 2, 5, 3))
    valid = np.zeros(n, dtype=np.uint8)
    for h, side in enumerate(SIDES):
        T = B_inv @ raw.transforms[f"{side}Hand"].astype(np.float64)
        q = np.stack([raw.transforms[f"{side}{t}"][:, :3, 3] for t in TIP_JOINTS], axis=1)
        q = np.einsum("nij,nkj->nki", B_inv[:, :3, :3], q) + B_inv[:, None, :3, 3]
        R, o = T[:, :3, :3].copy(), T[:, :3, 3].copy()
        local = np.einsum("nji,nkj->nki", R, q - o[:, None])
        ok = _validity(raw, side, cfg) & _speed_ok(o, local, cfg)
        for j in ("hip", f"{side}Hand") + tuple(f"{side}{t}" for t in TIP_JOINTS):
            if j in untracked:
                ok &= ~untracked[j]
        _smooth_hand(R, o, q, ok, cfg)
        wrist[:, h, :3, :3], wrist[:, h, :3, 3], wrist[:, h, 3, 3] = R, o, 1
        tips[:, h] = q
        valid |= np.where(ok, LEFT if h == 0 else RIGHT, 0).astype(np.uint8)
    if raw.confidences is None:
        valid |= CONF_UNKNOWN
    out = retarget(wrist, tips, EGODEX_AXES)
    a = raw.attrs
    meta = {k: a[k] for k in sorted(a) if k not in ("llm_description", "llm_description2")}
    meta = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in meta.items()}
    lost = [m for j, m in untracked.items() if j != "camera"]
    if lost:
        meta["untracked_frames"] = int(np.any(lost, axis=0).sum())
    return EpisodeRecord(
        path=raw.path, task=str(a.get("task", "")), instruction=instruction,
        session=str(a.get("session_name", "")), action=out.action, valid=valid,
        wrist=out.wrist, video=raw.video, confidence_known=raw.confidences is not None,
        metadata=meta,
    )


def find_episodes(root: Path, errors: list[tuple[str, str]] | None = None) -> list[Path]:
    """Every regular ``*.hdf5`` file under ``root`` (symlinks followed, loops cut), sorted by
    relative path (the episode order of a pool).

    What cannot be an episode is appended to ``errors`` as ``(path, reason)`` and skipped: a
    folder that cannot be listed, a ``.hdf5`` that is not a regular file (a FIFO would hang the
    reader), a folder named ``*.hdf5``, a name that is not valid UTF-8.
    """
    import os
    import stat

    root = Path(root)
    errors = errors if errors is not None else []
    found: list[Path] = []
    seen: set[tuple[int, int]] = set()

    def show(p: Path) -> str:
        rel = os.fsencode(p.relative_to(root)) if p != root else b"."
        return rel.decode("utf-8", "backslashreplace")

    def walk(d: Path) -> None:
        try:
            st = d.stat()
            if (st.st_dev, st.st_ino) in seen:
                return  # a symlink loop, or the same folder reached twice
            seen.add((st.st_dev, st.st_ino))
            entries = sorted(os.scandir(d), key=lambda e: e.name)
        except OSError as e:
            errors.append((show(d), f"folder cannot be read ({e.strerror or e}); skipped"))
            return
        for e in entries:
            p = Path(e.path)
            try:
                is_dir = e.is_dir()  # follows symlinks
                if e.is_symlink():
                    os.stat(p)  # a link to nowhere (an unmounted data drive, a loop)
            except OSError as err:
                errors.append((show(p), f"link cannot be followed ({err.strerror or err}); "
                                        "skipped"))
                continue
            if is_dir:
                if e.name.endswith(".hdf5"):  # named like an episode: say so, never silently
                    errors.append((show(p), "a folder, not an episode file; skipped (what it "
                                            "holds is searched like any folder)"))
                walk(p)
                continue
            if not e.name.endswith(".hdf5"):
                continue
            try:
                os.fsencode(e.name).decode("utf-8")
            except UnicodeDecodeError:
                errors.append((show(p), "file name is not valid UTF-8; skipped"))
                continue
            try:
                mode = os.stat(p).st_mode
            except OSError as err:
                errors.append((show(p), f"cannot be read ({err.strerror or err}); skipped"))
                continue
            if not stat.S_ISREG(mode):
                kind = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) \
                    else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "special"
                errors.append((show(p), f"not a regular file ({kind}); skipped"))
                continue
            found.append(p)

    walk(root)
    errors.sort()
    return sorted(found, key=lambda p: p.relative_to(root).as_posix())
