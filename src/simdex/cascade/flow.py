"""Stage III, re-ranking: clip-level optical-flow descriptors compared by cosine similarity.

A sample's clip is its 31-frame window ``t … t+30`` (:data:`simdex.layout.WINDOW`). The
descriptor of a clip is built as follows (settings in :class:`FlowConfig`):

1. Frames are grey and downscaled to ``width`` pixels (height keeps the aspect ratio).
2. DIS optical flow (OpenCV) between frames ``i`` and ``i+step`` for ``i = t, t+step, …``, so a
   window has ``(WINDOW-1) // step`` frame pairs (15 by default).
3. Camera motion is removed: the robot's head camera and the human's headset differ in how and
   how much they move, so the median flow vector of each pair (the dominant, global motion) is
   subtracted. Flow is measured in image widths per step, so frame size does not matter, and
   vectors shorter than ``min_magnitude`` (decoder and flow noise) are dropped. With
   ``hands`` > 0 each vector's magnitude is weighted by a gaussian around the hands projected
   into the frame (:func:`hand_track`: EgoDex's joints through the episode's camera; a robot
   whose camera is known writes its own track), so the hands' motion counts, not the scene's.
4. Each pair gives a magnitude-weighted orientation histogram (``bins`` bins, soft-assigned to
   the two nearest bins) per cell of a ``grid`` over the image, divided by the pixel count.
5. The window's pairs are split into ``segments`` consecutive time segments (or, with
   ``pyramid``, the whole window, its halves and its quarters); the histograms of each
   segment's pairs are summed. Segment by cell by bin gives ``D = segments·rows·cols·bins``
   values (216 by default), raised to ``power`` (0.5: a square root, so one fast-moving region
   does not outweigh the rest) and l2-normalised (per pyramid level).

A clip without motion (every vector below ``min_magnitude``) has the zero descriptor;
:func:`is_static` flags it and :func:`rerank` scores it 0, never NaN.

Windows of one episode share frame pairs, so :func:`window_descriptors` computes each pair's
histogram once and sums per window. The sum is taken pair by pair in a fixed order (not as a
difference of cumulative sums), so a window's descriptor has the same bytes whichever other
windows are computed with it, and equals :func:`clip_descriptor` of the clip alone. The same
holds for :class:`DescriptorCache`, which stores pair histograms and computes every pair of a
video in one decode and flow pass.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.errors import InputError, SimdexError
from simdex.io import atomic_save_npy, atomic_write_json, load_npy, read_json
from simdex.layout import WINDOW
from simdex.video import read_frames

log = logging.getLogger(__name__)

PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}
"""DIS presets by name (cv2.DISOPTICAL_FLOW_PRESET_*)."""
PYRAMID = (1, 2, 4)
"""Segments of the temporal pyramid's levels: the whole window, halves, quarters."""
HAND_POINTS = ("Hand", "ThumbTip", "IndexFingerTip", "MiddleFingerTip", "RingFingerTip",
               "LittleFingerTip")
"""EgoDex joints per hand projected for :func:`hand_track`: the wrist and the fingertips."""


@dataclass(frozen=True)
class FlowConfig:
    """Settings of the flow descriptor; :meth:`key` names a descriptor cache.

    Attributes
    ----------
    width : int
        Frames are downscaled to this width (pixels) before flow. Default 160.
    step : int
        Flow between frames ``i`` and ``i+step``. Default 2 (15 pairs per window; also skips the
        repeated frames of the G1 head camera).
    preset : str
        DIS preset, ``"ultrafast"``, ``"fast"`` (default) or ``"medium"``. At 160 px, fast costs
        well under a millisecond per pair, less than decoding one 1080p frame.
    bins : int
        Orientation bins. Default 8.
    grid : (int, int)
        Spatial cells, rows by columns. Default (3, 3).
    segments : int
        Time segments of a window. Default 3.
    subtract_median : bool
        Subtract each pair's median flow (global camera motion). Default True.
    ego_motion : str
        How camera motion is removed before the histograms: ``"median"`` (the default): the
        pair's median flow vector, when ``subtract_median``; or ``"homography"``: a homography
        fitted to the flow on the image's border (RANSAC) predicts a static scene's flow under
        the camera's motion, and that is subtracted. Measured side by side in
        ``docs/benchmarks.md`` ("stage3"): on real clips (G1 head camera against EgoDex) the
        median rule finds pick-and-place for 72 % of G1 windows, the homography for 38 %
        (chance 33 %): a still robot camera and a moving head camera are then treated
        differently, which the descriptor cannot afford across domains.
    homography_min_px : float
        With ``"homography"``: a pair whose fitted camera flow averages less than this (pixels at
        the flow width) is treated as a still camera, and the median rule applies (on a robot's
        head camera the fit only adds noise). Default 0.5.
    min_magnitude : float
        Flow vectors shorter than this, in image widths per step, are ignored. Default 0.002
        (0.32 px at 160 px).
    power : float
        Exponent applied to the summed histograms before normalising. Default 0.5.
    hands : float
        Flow weighted around the hands: each pixel's magnitude is multiplied by a gaussian of
        this width (image widths) around the nearest projected hand point of the pair's two
        frames (:func:`hand_track`: EgoDex's joints through the episode's camera; a
        ``<video>.hands.npy`` track where a robot's camera is known). A pair without a known
        hand point, or a video without a track (the G1 head camera), keeps the whole frame.
        0 weights every pixel alike. Default 0.1, by measurement (``docs/benchmarks.md``,
        "stage3"): flow alone finds the task more often on real clips (G1 against EgoDex) and
        on the synthetic renders than over the whole frame, and fused at the default weight it
        is at least as good as Stage II.
    pyramid : bool
        A temporal pyramid instead of ``segments``: the whole window, its halves and its
        quarters (7 segments), each level l2-normalised and weighted alike. Default False.
    window : int
        Frames per clip. Default :data:`simdex.layout.WINDOW` (31).
    """

    width: int = 160
    step: int = 2
    preset: str = "fast"
    bins: int = 8
    grid: tuple[int, int] = (3, 3)
    segments: int = 3
    subtract_median: bool = True
    ego_motion: str = "median"
    homography_min_px: float = 0.5
    min_magnitude: float = 0.002
    power: float = 0.5
    hands: float = 0.1
    pyramid: bool = False
    window: int = WINDOW

    def __post_init__(self) -> None:
        object.__setattr__(self, "grid", tuple(int(v) for v in self.grid))  # JSON gives lists
        if len(self.grid) != 2:
            raise SimdexError(f"FlowConfig.grid: want (rows, cols), got {self.grid}")
        if self.preset not in PRESETS:
            raise SimdexError(f"FlowConfig.preset: {self.preset!r} is not one of {list(PRESETS)}")
        if not 1 <= self.step < self.window:
            raise SimdexError(f"FlowConfig.step: {self.step} not in 1..{self.window - 1}")
        if not 1 <= self.segments <= self.n_pairs:
            raise SimdexError(f"FlowConfig.segments: {self.segments} not in 1..{self.n_pairs}")
        if self.ego_motion not in ("median", "homography"):
            raise SimdexError(f"FlowConfig.ego_motion: {self.ego_motion!r} is not 'median' or "
                              "'homography'")
        if self.pyramid and self.n_pairs < 4:
            raise SimdexError(f"FlowConfig.pyramid: needs 4 frame pairs, has {self.n_pairs}")
        if not 0 <= self.hands < float("inf"):
            raise SimdexError(f"FlowConfig.hands: {self.hands} is not a width >= 0")
        if self.width < 16 or self.bins < 1 or min(self.grid) < 1 or self.power <= 0:
            raise SimdexError(f"FlowConfig: bad width, bins, grid or power in {self}")

    @property
    def n_pairs(self) -> int:
        """Frame pairs per window."""
        return (self.window - 1) // self.step

    @property
    def levels(self) -> tuple[int, ...]:
        """Segments per pyramid level: ``(1, 2, 4)`` with ``pyramid``, else ``(segments,)``."""
        return PYRAMID if self.pyramid else (self.segments,)

    @property
    def dim(self) -> int:
        """Descriptor length D."""
        return sum(self.levels) * self.grid[0] * self.grid[1] * self.bins

    def key(self) -> str:
        """A short hash of every setting: equal keys, equal descriptors. (Settings added after
        the first caches were written leave the key unchanged at their defaults.)"""
        d = asdict(self)
        if d["ego_motion"] == "median":
            d.pop("ego_motion")
            d.pop("homography_min_px")
        for name in ("hands", "pyramid"):
            if not d[name]:
                d.pop(name)
        text = json.dumps(d, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def pair_key(self) -> str:
        """A short hash of the settings a pair histogram depends on (not ``segments``,
        ``pyramid``, ``power`` or ``window``, which only sum pairs into windows): equal keys,
        equal pair histograms, one cache (:class:`DescriptorCache`)."""
        d = asdict(self)
        for name in ("segments", "pyramid", "power", "window"):
            d.pop(name)
        if d["ego_motion"] == "median":
            d.pop("homography_min_px")
        text = json.dumps({"pairs": 1, **d}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def _flow_frames(frames: np.ndarray, config: FlowConfig) -> np.ndarray:
    """Grey uint8 frames at the configured width (converted only if they are not already)."""
    import cv2

    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim not in (3, 4):
        raise SimdexError(f"frames: want uint8 (n, H, W) or (n, H, W, 3), got "
                          f"{frames.dtype} {frames.shape}")
    if frames.ndim == 4:
        frames = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames])
    n, h, w = frames.shape
    if w == config.width:
        return frames
    size = (config.width, max(1, round(h * config.width / w)))
    return np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])


def _cells(h: int, w: int, grid: tuple[int, int]) -> np.ndarray:
    """int64 (h*w,): the grid cell of every pixel, row-major."""
    rows = np.arange(h) * grid[0] // h
    cols = np.arange(w) * grid[1] // w
    return (rows[:, None] * grid[1] + cols[None, :]).ravel()


def _homography_flow(field: np.ndarray, step: int = 8) -> np.ndarray:
    """The flow ``(H, W, 2)`` a homography fitted to ``field`` predicts (RANSAC over a grid of
    points every ``step`` pixels on the image's top and side borders); zero when the fit
    fails."""
    import cv2

    h, w = field.shape[:2]
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    # the image's border: in an egocentric view the hands work in the middle and below, and a
    # fit over the whole frame would take a large moving arm for the camera's motion
    border = (ys < h / 4) | (xs < w / 6) | (xs > w * 5 / 6)
    ys, xs = ys[border], xs[border]
    src = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    dst = src + field[ys.ravel(), xs.ravel()]
    if len(src) < 8:
        return np.zeros_like(field)
    cv2.setRNGSeed(0)  # RANSAC samples: the same pair gives the same fit in any process
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 1.0)
    if H is None:
        return np.zeros_like(field)
    yy, xx = np.mgrid[0:h, 0:w]
    pts = np.stack([xx.ravel(), yy.ravel(), np.ones(h * w)], axis=1) @ H.T
    pred = pts[:, :2] / np.where(np.abs(pts[:, 2:]) > 1e-9, pts[:, 2:], 1e-9)
    return (pred - np.stack([xx.ravel(), yy.ravel()], axis=1)).reshape(h, w, 2).astype(
        field.dtype)


def egodex_hand_track(path: str | Path, min_conf: float = 0.5) -> np.ndarray:
    """The hands of an EgoDex episode projected into its video.

    Each wrist and fingertip (:data:`HAND_POINTS`) goes through ``transforms/camera``
    (camera-to-world, OpenCV axes) and ``camera/intrinsic`` (the constant when the file's is
    empty). Image coordinates are divided by twice the principal point (the intrinsics are for
    1920x1080 with the principal point at the centre), so they hold at any video size.

    Parameters
    ----------
    path : the episode's ``N.hdf5``
    min_conf : a hand whose wrist confidence is below this is unknown in that frame (a lost
        hand's transforms still drift plausibly); a file without confidences trusts every frame

    Returns
    -------
    float32 array of shape (n, 12, 2)
        ``(x / W, y / H)`` per frame and point (left hand first); NaN where unknown or behind
        the camera.

    Raises
    ------
    InputError
        The file cannot be read or lacks the camera or a hand joint.
    """
    import h5py

    from simdex.sources.egodex import DEFAULT_INTRINSIC

    names = [f"{side}{j}" for side in ("left", "right") for j in HAND_POINTS]
    try:
        with h5py.File(path, "r") as f:
            cam = np.asarray(f["transforms/camera"][()], np.float64)
            pts = np.stack([np.asarray(f[f"transforms/{j}"][()], np.float64)[:, :3, 3]
                            for j in names], axis=1)                    # (n, 12, 3)
            conf = None
            if "confidences" in f:
                conf = np.stack([np.asarray(f[f"confidences/{side}Hand"][()], np.float64)
                                 for side in ("left", "right")], axis=1)  # (n, 2)
            K = DEFAULT_INTRINSIC.astype(np.float64)
            if "camera/intrinsic" in f and f["camera/intrinsic"].shape == (3, 3):
                K = np.asarray(f["camera/intrinsic"][()], np.float64)
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise InputError(str(path), f"no hand track ({type(e).__name__}: {e})") from None
    if cam.ndim != 3 or cam.shape[1:] != (4, 4) or len(cam) != len(pts):
        raise InputError(str(path), f"transforms/camera has shape {cam.shape}")
    inv = np.linalg.inv(cam)
    c = np.einsum("nij,nkj->nki", inv[:, :3, :3], pts) + inv[:, None, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (c @ K.T)[..., :2] / c[..., 2:3]
    uv /= 2 * K[[0, 1], [2, 2]]
    bad = ~(c[..., 2] > 0.05) | ~np.isfinite(uv).all(axis=-1)
    if conf is not None:
        bad |= np.repeat(conf < min_conf, len(HAND_POINTS), axis=1)
    uv[bad] = np.nan
    return uv.astype(np.float32)


def hand_track(video: str | Path) -> tuple[np.ndarray | None, Path | None]:
    """The projected hands of a video's frames, where its camera is known.

    Looked for beside the video: ``<video stem>.hands.npy`` (float32 ``(n, k, 2)``, the same
    normalised coordinates, NaN where unknown; what a renderer or a robot's calibrated camera
    writes), else the EgoDex ``<video stem>.hdf5`` (:func:`egodex_hand_track`).

    Returns
    -------
    (float32 array of shape (n, k, 2), the file it came from), or (None, None): no known
    camera (a LeRobot robot video: the G1 head camera's pose is not recorded), or the file is
    unusable (logged).
    """
    video = Path(video)
    side = video.with_name(video.stem + ".hands.npy")
    try:
        if side.is_file():
            track = load_npy(side, mmap=False)
            if track.ndim != 3 or track.shape[2] != 2:
                raise InputError(str(side), f"hand track has shape {track.shape}, want (n, k, 2)")
            return track.astype(np.float32), side
        h5 = video.with_suffix(".hdf5")
        if h5.is_file():
            return egodex_hand_track(h5), h5
    except (InputError, ValueError, OSError) as e:
        log.warning("no hand weighting for %s: %s", video, getattr(e, "reason", e))
    return None, None


def _hand_weights(points: np.ndarray, h: int, w: int, sigma: float) -> np.ndarray | None:
    """float64 (h*w,): a gaussian of ``sigma`` image widths around the nearest of ``points``
    ``(k, 2)`` (normalised, NaN unknown); None when no point is known."""
    pts = points[np.isfinite(points).all(axis=1)]
    if not len(pts):
        return None
    ys = (np.arange(h) + 0.5) / w          # in image widths, like sigma
    xs = (np.arange(w) + 0.5) / w
    px, py = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64) * h / w
    d2 = ((xs[None, None, :] - px[:, None, None]) ** 2
          + (ys[None, :, None] - py[:, None, None]) ** 2).min(axis=0)
    return np.exp(-d2 / (2 * sigma * sigma)).ravel()


def pair_histograms(frames: np.ndarray, firsts: np.ndarray, config: FlowConfig,
                    track: np.ndarray | None = None) -> np.ndarray:
    """Orientation histograms of the flow between frames ``i`` and ``i+step``, ``i`` in firsts.

    Parameters
    ----------
    frames : uint8 array of shape (n, H, W)
        Grey frames at the configured width.
    firsts : int array of shape (m,)
        First frame of each pair; ``firsts + step < n``.
    config : FlowConfig
    track : float array of shape (n, k, 2), optional
        With ``config.hands``: the projected hands per frame (:func:`hand_track`).

    Returns
    -------
    float64 array of shape (m, rows*cols, bins)
        Per cell and bin, the summed flow magnitude (image widths per step) over the pixel count.
    """
    import cv2

    n, h, w = frames.shape
    dis = cv2.DISOpticalFlow_create(PRESETS[config.preset])
    cells = _cells(h, w, config.grid) * config.bins
    size = config.grid[0] * config.grid[1] * config.bins
    out = np.zeros((len(firsts), size), np.float64)
    for row, i in enumerate(np.asarray(firsts, np.int64)):
        field = dis.calc(frames[i], frames[i + config.step], None)
        moved = False
        if config.ego_motion == "homography":
            pred = _homography_flow(field)
            # a camera that barely moves (a robot's head camera): the fit would only add noise
            if np.abs(pred).mean() > config.homography_min_px:
                field, moved = field - pred, True
        flow = field.reshape(-1, 2).astype(np.float64) / w
        if config.subtract_median and not moved:
            flow -= np.median(flow, axis=0)
        mag = np.hypot(flow[:, 0], flow[:, 1])
        mag[mag < config.min_magnitude] = 0.0
        if config.hands and track is not None:
            weight = _hand_weights(np.concatenate([track[i], track[i + config.step]]), h, w,
                                   config.hands)
            if weight is not None:
                mag *= weight
        pos = np.mod(np.arctan2(flow[:, 1], flow[:, 0]), 2 * np.pi) * (config.bins / (2 * np.pi))
        lo = np.floor(pos)
        frac = pos - lo
        lo = lo.astype(np.int64) % config.bins
        hi = (lo + 1) % config.bins
        out[row] = (np.bincount(cells + lo, mag * (1 - frac), minlength=size)
                    + np.bincount(cells + hi, mag * frac, minlength=size))
    out /= h * w
    return out.reshape(len(firsts), -1, config.bins)


def _finish(summed: np.ndarray, config: FlowConfig) -> np.ndarray:
    """(k, segments, cells, bins) sums -> (k, D) float32, powered and l2-normalised (per
    pyramid level, each level then weighted 1/sqrt(levels), so a row's norm is 1 or 0)."""
    flat = np.power(summed.reshape(len(summed), -1), config.power)
    levels = np.cumsum((0,) + config.levels) * (flat.shape[1] // sum(config.levels))
    for a, b in zip(levels[:-1], levels[1:], strict=True):
        norm = np.linalg.norm(flat[:, a:b], axis=1, keepdims=True) * np.sqrt(len(config.levels))
        flat[:, a:b] = np.divide(flat[:, a:b], norm, out=np.zeros_like(flat[:, a:b]),
                                 where=norm > 0)
    return flat.astype(np.float32)


def _segment_bounds(config: FlowConfig) -> list[tuple[int, int]]:
    """Pair ranges ``[a, b)`` of the window's segments, level after level."""
    out = []
    for segs in config.levels:
        bounds = np.linspace(0, config.n_pairs, segs + 1).round().astype(int)
        out += list(zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True))
    return out


def window_descriptors(frames: np.ndarray, starts: Sequence[int] | np.ndarray,
                       config: FlowConfig | None = None, track: np.ndarray | None = None
                       ) -> np.ndarray:
    """Descriptors of the windows ``s … s+window-1`` of one episode's frames.

    Parameters
    ----------
    frames : uint8 array of shape (n, H, W) or (n, H, W, 3)
        The episode's frames, ideally already grey at ``config.width`` (see
        :func:`simdex.video.read_frames`); others are converted.
    starts : int array of shape (k,)
        Window start frames, ``0 <= s`` and ``s + window <= n``.
    config : FlowConfig, optional
    track : float array of shape (n, k, 2), optional
        The projected hands (:func:`hand_track`), used with ``config.hands``; a track whose
        length is not ``n`` is ignored (logged).

    Returns
    -------
    float32 array of shape (k, D)
        l2-normalised rows; zero rows for clips without motion.
    """
    config = config or FlowConfig()
    starts = np.asarray(starts, np.int64).reshape(-1)
    frames = _flow_frames(frames, config)
    n = len(frames)
    bad = starts[(starts < 0) | (starts + config.window > n)]
    if len(bad):
        raise SimdexError(f"window starts {bad[:5].tolist()} do not fit {n} frames "
                          f"(window {config.window})")
    if not len(starts):
        return np.zeros((0, config.dim), np.float32)
    if track is not None and len(track) != n:
        log.warning("hand track has %d frames, the video %d: whole frames", len(track), n)
        track = None
    firsts = starts[:, None] + config.step * np.arange(config.n_pairs)[None, :]  # (k, n_pairs)
    unique, inverse = np.unique(firsts, return_inverse=True)
    hists = pair_histograms(frames, unique, config, track)  # each pair's flow computed once
    return windows_from_pairs(hists, inverse.reshape(firsts.shape), config)


def windows_from_pairs(hists: np.ndarray, pairs: np.ndarray, config: FlowConfig) -> np.ndarray:
    """Window descriptors from pair histograms.

    Parameters
    ----------
    hists : float64 array of shape (m, cells, bins)
        From :func:`pair_histograms`.
    pairs : int array of shape (k, n_pairs)
        Per window, the rows of ``hists`` of its pairs in time order.
    config : FlowConfig

    Returns
    -------
    float32 array of shape (k, D)
    """
    per_window = hists[pairs]  # (k, n_pairs, cells, bins)
    # summed pair by pair in a fixed order: the same bytes however the pairs were gathered
    summed = np.stack([per_window[:, a:b].sum(axis=1) for a, b in _segment_bounds(config)],
                      axis=1)
    return _finish(summed, config)


def clip_descriptor(frames: np.ndarray, config: FlowConfig | None = None) -> np.ndarray:
    """Descriptor of one clip.

    Parameters
    ----------
    frames : uint8 array of shape (window, H, W) or (window, H, W, 3)
    config : FlowConfig, optional

    Returns
    -------
    float32 array of shape (D,)
    """
    config = config or FlowConfig()
    if len(frames) != config.window:
        raise SimdexError(f"clip has {len(frames)} frames, want {config.window}")
    return window_descriptors(frames, [0], config)[0]


def is_static(descs: np.ndarray) -> np.ndarray:
    """bool (k,) (or a scalar for one (D,) row): the descriptor is zero, the clip has no motion."""
    return ~np.any(np.asarray(descs) != 0, axis=-1)


def rerank(anchor_desc: np.ndarray | None, cand_descs: np.ndarray,
           has_video: np.ndarray) -> np.ndarray:
    """Flow scores of an anchor's candidates: cosine similarity of descriptors.

    Parameters
    ----------
    anchor_desc : float array of shape (D,), or None when the anchor has no video
    cand_descs : float array of shape (k, D)
        Rows of candidates without video are ignored.
    has_video : bool array of shape (k,)

    Returns
    -------
    float64 array of shape (k,)
        Cosine similarity in [-1, 1]; NaN where the candidate (or the anchor) has no video or
        a static clip (no motion to compare): nothing verified, so nothing to reorder by.
    """
    cand = np.asarray(cand_descs, np.float64)
    has_video = np.asarray(has_video, bool).reshape(-1)
    if cand.ndim != 2 or len(cand) != len(has_video):
        raise SimdexError(f"cand_descs {cand.shape} and has_video {has_video.shape} disagree")
    scores = np.full(len(cand), np.nan)
    if anchor_desc is None:
        return scores
    anchor = np.asarray(anchor_desc, np.float64).reshape(-1)
    if anchor.shape[0] != cand.shape[1]:
        raise SimdexError(f"anchor descriptor has {anchor.shape[0]} values, candidates "
                          f"{cand.shape[1]}")
    norms = np.linalg.norm(cand, axis=1) * np.linalg.norm(anchor)
    dots = cand @ anchor
    cos = np.divide(dots, norms, out=np.full_like(dots, np.nan), where=norms > 0)
    scores[has_video] = np.clip(cos[has_video], -1.0, 1.0)
    return scores


RERANK_RRF_K = 60.0
"""The rank-fusion constant of Stage III (the paper's recall fusion uses 60 too)."""


def rerank_order(stage2_rank: np.ndarray, flow_score: np.ndarray, weight: float = 1.0,
                 rrf_k: float = RERANK_RRF_K) -> np.ndarray:
    """The Stage III order of an anchor's candidates: Stage II's rank fused with flow's.

    Sort the candidates by Stage II rank (ties by index); that fixes a list of positions.
    Candidates without a flow score (NaN: no video or a static clip, on either side) keep their
    positions, so an unverified candidate never moves up or down on a missing score. The
    positions held by scored candidates go back to them in the order of the weighted
    reciprocal-rank fusion ``1 / (rrf_k + r2) + weight / (rrf_k + r3)``, where ``r2`` is the
    candidate's place in the Stage II list and ``r3`` its place among the scored candidates by
    flow similarity (ties by Stage II rank, then index). ``weight`` 0 keeps the Stage II order;
    ``inf`` orders the scored candidates by flow alone.

    Parameters
    ----------
    stage2_rank : int or float array of shape (k,)
        Stage II rank (lower is better).
    flow_score : float array of shape (k,)
        From :func:`rerank`; NaN where unverified.
    weight, rrf_k : the fusion's Stage III weight (Stage II's is 1) and constant

    Returns
    -------
    int64 array of shape (k,)
        Candidate indices, best first.
    """
    rank = np.asarray(stage2_rank).reshape(-1)
    score = np.asarray(flow_score, np.float64).reshape(-1)
    if rank.shape != score.shape:
        raise SimdexError(f"stage2_rank {rank.shape} and flow_score {score.shape} disagree")
    idx = np.arange(len(rank))
    order = np.lexsort((idx, rank))  # Stage II order
    video = ~np.isnan(score[order])
    movers = order[video]
    if len(movers) and weight > 0:
        r2 = np.flatnonzero(video) + 1.0                      # places in the Stage II list
        by_flow = np.lexsort((movers, rank[movers], -score[movers]))
        r3 = np.empty(len(movers))
        r3[by_flow] = np.arange(1, len(movers) + 1)
        if np.isinf(weight):
            fused = -r3
        else:
            fused = 1.0 / (rrf_k + r2) + weight / (rrf_k + r3)
        movers = movers[np.lexsort((movers, rank[movers], -fused))]
    out = order.copy()
    out[video] = movers
    return out.astype(np.int64)


class DescriptorCache:
    """Flow descriptors on disk, per (video file, config): one decode and flow pass per video.

    What is stored is each video's *pair histograms* (:func:`pair_histograms`), not window
    descriptors: a window's descriptor is the fixed-order sum of its pairs'
    (:func:`windows_from_pairs`), the same bytes as :func:`window_descriptors` of the clip.
    With ``full_pass`` (the default) the first request for any window of a video decodes it
    once and computes every pair of it, so every later window of that episode, from this run
    or a later one, costs no decoding and no flow: at scale an episode is asked for many
    windows (``docs/benchmarks.md``, "stage3-scale", measures the trade). Without it only the
    pairs of the requested windows are computed (still one decode per call), and later calls
    add the pairs they miss.

    Layout under ``directory``::

        pairs-<pair key>/config.json          the FlowConfig that first wrote it
        pairs-<pair key>/<video>.pairs.npy    per video, rows (first int64, hist float64
                                              (cells*bins,)), sorted by first frame
        pairs-<pair key>/index.json           <video> -> path, size, mtime_ns, n_frames, n_pairs

    ``<video>`` hashes the video's resolved path, size and modification time (and, with
    ``config.hands``, its hand track's), so a changed file gets a new entry. Each ``.npy`` is
    replaced atomically, so a killed job leaves a consistent cache and a rerun computes only
    what is missing; two processes filling one video at once both write a complete file. The
    index is a listing for people and tools; nothing depends on it.

    ``computed`` counts windows whose pairs were not all cached (a miss), ``decoded`` videos
    decoded and ``pairs`` pairs computed, by this object.
    """

    def __init__(self, directory: str | Path, config: FlowConfig | None = None,
                 full_pass: bool = True):
        self.directory = Path(directory)
        self.config = config or FlowConfig()
        self.full_pass = full_pass
        self.computed = 0
        self.decoded = 0
        self.pairs = 0

    @property
    def root(self) -> Path:
        """The folder of this config's pair histograms (shared by configs that differ only in
        how pairs are summed into windows, :meth:`FlowConfig.pair_key`)."""
        return self.directory / f"pairs-{self.config.pair_key()}"

    def _dtype(self) -> np.dtype:
        c = self.config
        return np.dtype([("first", "<i8"), ("hist", "<f8", (c.grid[0] * c.grid[1] * c.bins,))])

    def _video_key(self, path: Path) -> tuple[str, dict, np.ndarray | None]:
        if not path.is_file():
            raise InputError(str(path), "video file does not exist")
        st = path.stat()
        meta = {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
        text = f"{meta['path']}\0{meta['size']}\0{meta['mtime_ns']}"
        track = None
        if self.config.hands:
            track, src = hand_track(path)
            if src is not None:
                tst = src.stat()
                meta["hands"] = str(src.resolve())
                text += f"\0{meta['hands']}\0{tst.st_size}\0{tst.st_mtime_ns}"
        return hashlib.sha256(text.encode()).hexdigest()[:20], meta, track

    def _load(self, key: str) -> np.ndarray:
        file = self.root / f"{key}.pairs.npy"
        if file.is_file():
            try:
                rows = load_npy(file, mmap=False)
                if rows.dtype == self._dtype() and rows.ndim == 1:
                    return rows
                log.warning("%s: unexpected dtype %s, recomputing", file, rows.dtype)
            except (ValueError, OSError) as err:
                log.warning("%s: unreadable (%s), recomputing", file, err)
        return np.zeros(0, self._dtype())

    def cached(self, path: str | Path, starts: Sequence[int] | np.ndarray) -> bool:
        """Whether every pair of these windows is on disk (False for a missing video)."""
        path = Path(path)
        if not path.is_file():
            return False
        c = self.config
        starts = np.asarray(starts, np.int64).reshape(-1)
        firsts = starts[:, None] + c.step * np.arange(c.n_pairs)[None, :]
        return bool(np.isin(firsts, self._load(self._video_key(path)[0])["first"]).all())

    def descriptors(self, path: str | Path, starts: Sequence[int] | np.ndarray) -> np.ndarray:
        """Descriptors of the windows of a video starting at ``starts`` (frame indices in it).

        Parameters
        ----------
        path : str or Path
            The episode's video.
        starts : int array of shape (k,)

        Returns
        -------
        float32 array of shape (k, D), rows in the order of ``starts``.

        Raises
        ------
        InputError
            The video is missing or undecodable, or a window runs past its end.
        """
        c = self.config
        path = Path(path)
        starts = np.asarray(starts, np.int64).reshape(-1)
        if len(starts) and starts.min() < 0:
            raise InputError(str(path), f"window start {starts.min()} is negative")
        key, meta, track = self._video_key(path)
        rows = self._load(key)
        firsts = starts[:, None] + c.step * np.arange(c.n_pairs)[None, :]  # (k, n_pairs)
        have = np.isin(firsts, rows["first"])
        if not have.all():
            self.computed += int((~have.all(axis=1)).sum())
            rows = self._compute(path, key, meta, track, rows, firsts)
        pos = np.searchsorted(rows["first"], firsts)
        hists = rows["hist"].reshape(len(rows), c.grid[0] * c.grid[1], c.bins)
        return windows_from_pairs(hists, pos, c)

    def _compute(self, path: Path, key: str, meta: dict, track: np.ndarray | None,
                 rows: np.ndarray, firsts: np.ndarray) -> np.ndarray:
        c = self.config
        frames = read_frames(path, c.width)
        self.decoded += 1
        n = len(frames)
        if firsts[:, 0].max() + c.window > n:
            s = firsts[:, 0]
            raise InputError(str(path), f"window starts {s.min()}..{s.max()} do not fit its {n} "
                             f"frames (window {c.window})")
        if track is not None and len(track) != n:
            log.warning("%s: hand track has %d frames, the video %d: whole frames", path,
                        len(track), n)
            track = None
        want = np.arange(n - c.step) if self.full_pass else np.unique(firsts)
        missing = np.setdiff1d(want, rows["first"])
        new = np.zeros(len(missing), self._dtype())
        new["first"] = missing
        new["hist"] = pair_histograms(frames, missing, c, track).reshape(len(missing), -1)
        self.pairs += len(missing)
        merged = np.concatenate([rows, new])
        merged = merged[np.argsort(merged["first"], kind="stable")]
        if not (self.root / "config.json").is_file():
            atomic_write_json(self.root / "config.json", asdict(c))
        atomic_save_npy(self.root / f"{key}.pairs.npy", merged)
        self._index(key, {**meta, "n_frames": n, "n_pairs": len(merged)})
        return merged

    def _index(self, key: str, entry: dict) -> None:
        file = self.root / "index.json"
        try:
            index = read_json(file) if file.is_file() else {}
        except ValueError:
            log.warning("%s: unreadable, starting a new index", file)
            index = {}
        index[key] = entry
        atomic_write_json(file, index)
