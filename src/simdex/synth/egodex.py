"""Synthetic bimanual hand episodes in the real EgoDex layout (seeded, vectorised).

    >>> from simdex.synth import SynthConfig, write_egodex, synth_pool
    >>> files = write_egodex("out/synth", SynthConfig(seed=0, episodes=28))   # doctest: +SKIP
    >>> pool = synth_pool("out/pool", 1_000_000, SynthConfig(seed=0))         # doctest: +SKIP

An episode is one skill of :data:`simdex.synth.skills.SKILLS` executed back to back until the
episode ends (one execution lasts the skill's duration divided by the episode's speed). Per
episode the generator varies speed, amplitude, handedness (the whole motion is mirrored for a
left-handed operator), placement, hand size, and the operator's body: a hip that sways and turns
slowly and a head that follows the hands. Tracking noise is added to wrists and fingertips, and
confidences imitate the real files (wrists 0.9–1.0, fingertips 0.25–0.8, hip 1.0) with dropout
segments in which a hand's confidences collapse and its transforms freeze and drift.

Conventions are those of the real files (``docs/egodex-format.md``): world +Y up, metres, 30 Hz;
``hip`` +Y up, +Z forward, +X the subject's left; ``camera`` camera-to-world with OpenCV axes;
EgoDex wrist frames, mirrored between the hands. Only the joints simdex reads are written:
``hip``, ``camera``, both wrists, the ten fingertips and the knuckles
``{side}{Index,Middle,Little}FingerKnuckle`` and ``{side}ThumbKnuckle``.
"""

from __future__ import annotations

import logging
import os
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.errors import SimdexError
from simdex.sources.egodex import DEFAULT_INTRINSIC, RawEpisode
from simdex.synth import motion as mo
from simdex.synth.motion import KNUCKLE_JOINTS, SIDES, TIPS, EpisodeParams
from simdex.synth.skills import LIBRARY, SKILLS, Skill

log = logging.getLogger(__name__)

JOINT_NAMES: tuple[str, ...] = ("hip", "camera") + tuple(
    f"{s}{j}" for s in SIDES for j in ("Hand",) + TIPS + KNUCKLE_JOINTS)
"""Every ``transforms/<name>`` written; ``confidences/<name>`` for all but ``camera``."""
SURFACES = {"wood": "wooden table", "metal": "metal table", "white": "white table",
            "glass": "glass table"}
COLORS = ("red", "blue", "black", "white", "green", "yellow")


@dataclass(frozen=True)
class SynthConfig:
    """Settings of the synthetic generator.

    Attributes
    ----------
    seed : int
        Master seed; every episode's generator is derived from it and the episode's key.
    skills : tuple of str
        Skill names (keys of :data:`simdex.synth.skills.LIBRARY`: :data:`SKILLS` and the
        near-confusers); empty means all of :data:`SKILLS`.
    episodes : int
        Episodes written by :func:`write_egodex` (shared round-robin among the skills).
    frames : (int, int)
        Inclusive range of episode lengths in frames (30 Hz).
    video : bool
        Also render ``<i>.mp4`` beside each ``<i>.hdf5`` (:func:`write_egodex` only).
    video_size : (int, int)
        Width, height of rendered videos; the intrinsics are scaled from 1920x1080.
    left_handed : float
        Probability that an episode's operator is left-handed (the motion is mirrored).
    dropout : float
        Probability per hand and episode of a tracking dropout segment.
    lost_hand : float
        Probability per hand and episode that it is untracked (confidence 0) throughout.
    noise : float
        Scale of the tracking noise (1 = about 2 mm at the wrist, 3 mm at the fingertips).
    weights : tuple of float
        :func:`simdex.synth.synth_pool` only: the chance of each of ``skills`` per episode
        (normalised; empty: uniform, the draws of every pool before weights existed).
    """

    seed: int = 0
    skills: tuple[str, ...] = ()
    episodes: int = 28
    frames: tuple[int, int] = (90, 240)
    video: bool = False
    video_size: tuple[int, int] = (320, 180)
    left_handed: float = 0.3
    dropout: float = 0.25
    lost_hand: float = 0.02
    noise: float = 1.0
    weights: tuple[float, ...] = ()

    def skill_names(self) -> tuple[str, ...]:
        """The skills to generate, checked against the library."""
        names = tuple(self.skills) or tuple(SKILLS)
        bad = [s for s in names if s not in LIBRARY]
        if bad:
            raise SimdexError(f"unknown skill(s) {', '.join(bad)}; known: {', '.join(LIBRARY)}")
        w = tuple(self.weights)
        if w and (len(w) != len(names) or not all(np.isfinite(v) and v >= 0 for v in w)
                  or sum(w) <= 0):
            raise SimdexError(f"weights {w} must be {len(names)} numbers >= 0 (one per skill) "
                              "with a positive sum")
        lo, hi = self.frames
        if not 2 <= lo <= hi:
            raise SimdexError(f"frames range {self.frames} must satisfy 2 <= low <= high")
        return names

    def probabilities(self) -> np.ndarray | None:
        """Each skill's chance per pool episode, float64 (n_skills,), or None (uniform)."""
        if not self.weights:
            return None
        w = np.asarray(self.weights, np.float64)
        return w / w.sum()

    def to_dict(self) -> dict:
        d = asdict(self)
        if not self.weights:  # keeps the settings (and keys) of pools made before weights
            d.pop("weights")
        return d


def _draw_params(rng: np.random.Generator, sk: Skill, cfg: SynthConfig, n: int | None,
                 reverse: bool) -> EpisodeParams:
    lo, hi = cfg.frames
    return EpisodeParams(
        n=int(n if n is not None else rng.integers(lo, hi + 1)),
        speed=float(rng.uniform(0.8, 1.25)), amp=float(rng.uniform(0.8, 1.2)),
        scale=float(rng.uniform(0.88, 1.12)), left_handed=bool(rng.random() < cfg.left_handed),
        reverse=reverse, place=rng.uniform([-0.04, -0.03, -0.05], [0.04, 0.03, 0.05]),
        spread=float(rng.uniform(-0.03, 0.03)), phase0=float(rng.uniform(0.0, 0.08)),
        sitting=bool(rng.random() < 0.7))


def _confidences(rng: np.random.Generator, n: int, lost: np.ndarray) -> dict[str, np.ndarray]:
    """Confidences (n,) float32 like the real files', collapsed in lost frames."""
    joints = ("Hand",) + TIPS + KNUCKLE_JOINTS
    lo = np.array([0.9] + [0.25] * 5 + [0.55] * 4)
    hi = np.array([0.99] + [0.8] * 5 + [0.8] * 4)
    spread = np.array([0.02] + [0.05] * 9)
    base = rng.uniform(lo, hi, (2, len(joints)))                           # per hand and joint
    drop = np.where(lost, rng.uniform(0.0, 0.15, (2, n)), 1.0).T           # (n, 2)
    c = (base + spread * mo.smooth_noise(rng, (n, 2, len(joints)), 1.0, 10)) * drop[..., None]
    c = np.clip(c, 0.0, 1.0).astype(np.float32)
    conf = {"hip": np.ones(n, np.float32)}
    conf |= {f"{side}{j}": c[:, h, i] for h, side in enumerate(SIDES) for i, j in enumerate(joints)}
    return conf


def _attrs(rng: np.random.Generator, sk: Skill, which: str, p: EpisodeParams) -> dict:
    """File attributes with the real files' names and Python-side types."""
    obj = str(rng.choice(sk.objects))
    material = str(rng.choice(list(SURFACES)))
    d1, d2 = sk.templates[int(rng.integers(len(sk.templates)))]
    fmt = dict(obj=obj, surface=SURFACES[material])
    background, color = str(rng.choice(COLORS)), str(rng.choice(COLORS))
    month, day, hh, mm, ss = (int(x) for x in rng.integers([1, 1, 8, 0, 0], [13, 29, 19, 60, 60]))
    return {
        "task": sk.name,
        "llm_description": d1.format(**fmt),
        "llm_description2": d2.format(**fmt) if sk.llm_type == "reversible" else "None",
        "llm_type": sk.llm_type,
        "which_llm_description": which,
        "environment": (f"table:{material}, position:{'sitting' if p.sitting else 'standing'}, "
                        f"background:{background}, hand:{'left' if p.left_handed else 'right'}"),
        "object": f"object:{obj}, color:{color}",
        "session_name": f"2025-{month:02d}-{day:02d}_{hh:02d}-{mm:02d}-{ss:02d}.mov",
        "extra": f"C{int(rng.integers(1, 10))}",
        "annotated": True,
        "annotator_version": 0.3,
        "llm_objects": [obj, "table"],
        "llm_verbs": list(sk.verbs),
    }


def generate_episode(rng: np.random.Generator, skill: str, config: SynthConfig | None = None,
                     path: str = "", n_frames: int | None = None) -> RawEpisode:
    """One synthetic episode of ``skill``.

    Parameters
    ----------
    rng : the generator to draw from (the result is a function of its state)
    skill : a key of :data:`simdex.synth.skills.LIBRARY`
    config : variation and noise settings
    path : the episode's relative path (default ``<skill>/0.hdf5``)
    n_frames : episode length; default drawn from ``config.frames``

    Returns
    -------
    RawEpisode
        ``transforms`` (:data:`JOINT_NAMES`, float32 (n, 4, 4) joint-to-world),
        ``confidences`` (all but camera, float32 (n,)), ``attrs``, ``intrinsic`` (3, 3).
    """
    cfg = config or SynthConfig()
    if skill not in LIBRARY:
        raise SimdexError(f"unknown skill {skill!r}; known: {', '.join(LIBRARY)}")
    sk = LIBRARY[skill]
    which = str(rng.integers(1, 3)) if sk.llm_type == "reversible" else "1"
    p = _draw_params(rng, sk, cfg, n_frames, reverse=which == "2")
    o, R, close, grips = mo.hand_motion(rng, sk, p, mo.phase(rng, p, sk))
    lost = mo.dropouts(rng, p.n, cfg.lost_hand, cfg.dropout)
    mo.freeze(o, R, lost, rng)
    names, poses = mo.joints(o, R, close, grips, p.scale, rng, cfg.noise)
    names.append("camera")
    poses = np.concatenate([poses, mo.camera(rng, p, o)[:, None]], axis=1)
    B, hip = mo.body(rng, p)
    world = (B[:, None] @ poses).astype(np.float32)                        # (n, 21, 4, 4)
    transforms = {"hip": hip.astype(np.float32)}
    transforms |= {name: np.ascontiguousarray(world[:, i]) for i, name in enumerate(names)}
    conf = _confidences(rng, p.n, lost)
    return RawEpisode(path=path or f"{skill}/0.hdf5",
                      transforms={k: transforms[k] for k in JOINT_NAMES},
                      confidences={k: conf[k] for k in JOINT_NAMES if k != "camera"},
                      attrs=_attrs(rng, sk, which, p), video="",
                      intrinsic=DEFAULT_INTRINSIC.copy())


# ---------------------------------------------------------------------------------------------
# Files.


def _h5_attr(v):
    """Python attribute values to the real files' HDF5 types: vlen UTF-8 strings, an enum bool,
    float64, arrays of vlen strings."""
    import h5py

    if isinstance(v, bool):
        return np.bool_(v)
    if isinstance(v, float):
        return np.float64(v)
    if isinstance(v, list):
        return np.array(v, dtype=h5py.string_dtype())
    return v


def write_hdf5(raw: RawEpisode, path: str | Path) -> None:
    """Write ``raw`` as an EgoDex ``N.hdf5`` (uncompressed, contiguous, like the real files).

    Written to a temporary name and moved into place; modification times are not recorded, so
    equal episodes give equal bytes.
    """
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with h5py.File(tmp, "w", track_order=False) as f:
        for group, arrays in (("transforms", raw.transforms), ("confidences", raw.confidences)):
            if arrays is None:
                continue
            g = f.create_group(group)
            for name in sorted(arrays):
                g.create_dataset(name, data=arrays[name].astype(np.float32), track_times=False)
        intr = raw.intrinsic if raw.intrinsic is not None else DEFAULT_INTRINSIC
        f.create_group("camera").create_dataset("intrinsic", data=intr.astype(np.float32),
                                                track_times=False)
        for k in sorted(raw.attrs):
            f.attrs[k] = _h5_attr(raw.attrs[k])
    os.replace(tmp, path)


_BONES = [("Hand", "ThumbKnuckle"), ("ThumbKnuckle", "ThumbTip")] + [
    (a, b) for f in ("Index", "Middle", "Little")
    for a, b in (("Hand", f"{f}FingerKnuckle"), (f"{f}FingerKnuckle", f"{f}FingerTip"))
] + [("MiddleFingerKnuckle", "RingFingerTip"), ("IndexFingerKnuckle", "LittleFingerKnuckle")]


def _grid(hip0: np.ndarray, height: float) -> np.ndarray:
    """Segments (k, 2, 3) of a 10 cm grid on the table plane in front of the first hip pose."""
    fwd = np.array([hip0[0, 2], 0.0, hip0[2, 2]])
    fwd /= np.linalg.norm(fwd)
    left = np.cross([0.0, 1.0, 0.0], fwd)
    o = np.array([hip0[0, 3], height, hip0[2, 3]])
    a, b = np.arange(-0.6, 0.61, 0.1), np.arange(0.1, 1.01, 0.1)
    segs = [(o + x * left + b[0] * fwd, o + x * left + b[-1] * fwd) for x in a]
    segs += [(o + a[0] * left + z * fwd, o + a[-1] * left + z * fwd) for z in b]
    return np.array(segs)


def render_video(raw: RawEpisode, path: str | Path, size: tuple[int, int] = (320, 180)) -> None:
    """Render the hands' skeletons and a table grid from ``transforms/camera`` into an mp4.

    The intrinsics (``raw.intrinsic``, for 1920x1080) are scaled to ``size`` = (width, height);
    the video has exactly ``raw.n_frames`` frames at 30 fps (codec mp4v).
    """
    import cv2

    w, hgt = size
    K = (raw.intrinsic if raw.intrinsic is not None else DEFAULT_INTRINSIC).astype(np.float64)
    K = np.diag([w / 1920, hgt / 1080, 1.0]) @ K
    C_inv = np.linalg.inv(raw.transforms["camera"].astype(np.float64))          # (n, 4, 4)
    hands = {s: np.stack([raw.transforms[f"{s}{j}"][:, :3, 3] for j in ("Hand",) + TIPS
                          + KNUCKLE_JOINTS], axis=1) for s in SIDES}
    names = ("Hand",) + TIPS + KNUCKLE_JOINTS
    height = min(h[:, 0, 1].min() for h in hands.values()) - 0.04
    grid = _grid(raw.transforms["hip"][0].astype(np.float64), height).reshape(-1, 3)

    def project(pts: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        c = pts @ C_inv[t, :3, :3].T + C_inv[t, :3, 3]
        uv = (c @ K.T)[:, :2] / np.maximum(c[:, 2:3], 1e-6)
        return np.clip(uv, -1e4, 1e4).astype(np.int32), c[:, 2] > 0.05

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, hgt))
    try:
        for t in range(raw.n_frames):
            img = np.full((hgt, w, 3), 40, np.uint8)
            uv, ok = project(grid, t)
            for i in range(0, len(uv), 2):
                if ok[i] and ok[i + 1]:
                    cv2.line(img, tuple(uv[i]), tuple(uv[i + 1]), (90, 90, 90), 1)
            for s, color in zip(SIDES, ((80, 200, 80), (80, 80, 220)), strict=True):
                uv, ok = project(hands[s][t], t)
                idx = {nm: i for i, nm in enumerate(names)}
                for a, b in _BONES:
                    if ok[idx[a]] and ok[idx[b]]:
                        cv2.line(img, tuple(uv[idx[a]]), tuple(uv[idx[b]]), color, 2)
                for i in range(1, 6):
                    if ok[i]:
                        cv2.circle(img, tuple(uv[i]), 2, (255, 255, 255), -1)
            writer.write(img)
    finally:
        writer.release()
    os.replace(tmp, path)


def _episode_rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *key]))


def write_egodex(out_dir: str | Path, config: SynthConfig | None = None,
                 progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Write ``config.episodes`` episodes as ``<out>/<skill>/<i>.hdf5`` (and ``<i>.mp4``).

    Skills take turns (episode ``k`` is skill ``k % n_skills``, number ``k // n_skills`` in its
    folder); each episode's generator is seeded by (seed, skill name, number), so an episode does
    not change when other skills or more episodes are added.

    Returns
    -------
    list of Path : the HDF5 files, in generation order
    """
    cfg = config or SynthConfig()
    names = cfg.skill_names()
    out, files = Path(out_dir), []
    for k in range(cfg.episodes):
        skill, i = names[k % len(names)], k // len(names)
        rng = _episode_rng(cfg.seed, zlib.crc32(skill.encode()), i)
        raw = generate_episode(rng, skill, cfg, path=f"{skill}/{i}.hdf5")
        path = out / raw.path
        write_hdf5(raw, path)
        if cfg.video:
            render_video(raw, path.with_suffix(".mp4"), cfg.video_size)
        files.append(path)
        if progress:
            progress(k + 1, cfg.episodes)
    log.info("wrote %d synthetic EgoDex episodes under %s", len(files), out)
    return files
