"""Stage III, re-ranking: clip-level optical-flow descriptors compared by cosine similarity.

A sample's clip is its 31-frame window ``t … t+30`` (:data:`simdex.layout.WINDOW`). The
descriptor of a clip is built as follows (settings in :class:`FlowConfig`):

1. Frames are grey and downscaled to ``width`` pixels (height keeps the aspect ratio).
2. DIS optical flow (OpenCV) between frames ``i`` and ``i+step`` for ``i = t, t+step, …``, so a
   window has ``(WINDOW-1) // step`` frame pairs (15 by default).
3. Camera motion is removed: the robot's head camera and the human's headset differ in how and
   how much they move, so the median flow vector of each pair (the dominant, global motion) is
   subtracted. Flow is measured in image widths per step, so frame size does not matter, and
   vectors shorter than ``min_magnitude`` (decoder and flow noise) are dropped.
4. Each pair gives a magnitude-weighted orientation histogram (``bins`` bins, soft-assigned to
   the two nearest bins) per cell of a ``grid`` over the image, divided by the pixel count.
5. The window's pairs are split into ``segments`` consecutive time segments; the histograms of
   each segment's pairs are summed. Segment by cell by bin gives ``D = segments·rows·cols·bins``
   values (216 by default), raised to ``power`` (0.5: a square root, so one fast-moving region
   does not outweigh the rest) and l2-normalised.

A clip without motion (every vector below ``min_magnitude``) has the zero descriptor;
:func:`is_static` flags it and :func:`rerank` scores it 0, never NaN.

Windows of one episode share frame pairs, so :func:`window_descriptors` computes each pair's
histogram once and sums per window. The sum is taken pair by pair in a fixed order (not as a
difference of cumulative sums), so a window's descriptor has the same bytes whichever other
windows are computed with it, and equals :func:`clip_descriptor` of the clip alone.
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
        if self.width < 16 or self.bins < 1 or min(self.grid) < 1 or self.power <= 0:
            raise SimdexError(f"FlowConfig: bad width, bins, grid or power in {self}")

    @property
    def n_pairs(self) -> int:
        """Frame pairs per window."""
        return (self.window - 1) // self.step

    @property
    def dim(self) -> int:
        """Descriptor length D."""
        return self.segments * self.grid[0] * self.grid[1] * self.bins

    def key(self) -> str:
        """A short hash of every setting: equal keys, equal descriptors. (Settings added after
        the first caches were written leave the key unchanged at their defaults.)"""
        d = asdict(self)
        if d["ego_motion"] == "median":
            d.pop("ego_motion")
            d.pop("homography_min_px")
        text = json.dumps(d, sort_keys=True)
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


def pair_histograms(frames: np.ndarray, firsts: np.ndarray, config: FlowConfig) -> np.ndarray:
    """Orientation histograms of the flow between frames ``i`` and ``i+step``, ``i`` in firsts.

    Parameters
    ----------
    frames : uint8 array of shape (n, H, W)
        Grey frames at the configured width.
    firsts : int array of shape (m,)
        First frame of each pair; ``firsts + step < n``.
    config : FlowConfig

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
    """(k, segments, cells, bins) sums -> (k, D) float32, powered and l2-normalised."""
    flat = np.power(summed.reshape(len(summed), -1), config.power)
    norm = np.linalg.norm(flat, axis=1, keepdims=True)
    flat = np.divide(flat, norm, out=np.zeros_like(flat), where=norm > 0)
    return flat.astype(np.float32)


def window_descriptors(frames: np.ndarray, starts: Sequence[int] | np.ndarray,
                       config: FlowConfig | None = None) -> np.ndarray:
    """Descriptors of the windows ``s … s+window-1`` of one episode's frames.

    Parameters
    ----------
    frames : uint8 array of shape (n, H, W) or (n, H, W, 3)
        The episode's frames, ideally already grey at ``config.width`` (see
        :func:`simdex.video.read_frames`); others are converted.
    starts : int array of shape (k,)
        Window start frames, ``0 <= s`` and ``s + window <= n``.
    config : FlowConfig, optional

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
    firsts = starts[:, None] + config.step * np.arange(config.n_pairs)[None, :]  # (k, n_pairs)
    unique, inverse = np.unique(firsts, return_inverse=True)
    hists = pair_histograms(frames, unique, config)  # each pair's flow computed once
    per_window = hists[inverse.reshape(firsts.shape)]  # (k, n_pairs, cells, bins)
    bounds = np.linspace(0, config.n_pairs, config.segments + 1).round().astype(int)
    summed = np.stack([per_window[:, a:b].sum(axis=1) for a, b in zip(bounds[:-1], bounds[1:],
                                                                       strict=True)], axis=1)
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
    """Flow descriptors on disk, per (video file, window start, config); computed once.

    Layout under ``directory``::

        flow-<config key>/config.json   the FlowConfig
        flow-<config key>/<video>.npy   per video, rows (start int64, desc float32 (D,))
        flow-<config key>/index.json    <video> -> path, size, mtime_ns, n_frames, n_windows

    ``<video>`` hashes the video's resolved path, size and modification time, so a changed video
    gets a new file. Each ``.npy`` holds its own start frames and is replaced atomically, so a
    killed job leaves a consistent cache and a rerun computes only what is missing. The index
    is a listing for people and tools; nothing depends on it (two processes writing it at once
    can lose an entry, never a descriptor).

    Call :meth:`descriptors` once per video with every start you need: each call that misses
    decodes the video once. ``computed`` and ``decoded`` count windows computed and videos
    decoded by this object.
    """

    def __init__(self, directory: str | Path, config: FlowConfig | None = None):
        self.directory = Path(directory)
        self.config = config or FlowConfig()
        self.computed = 0
        self.decoded = 0

    @property
    def root(self) -> Path:
        """The folder of this config's descriptors."""
        return self.directory / f"flow-{self.config.key()}"

    def _dtype(self) -> np.dtype:
        return np.dtype([("start", "<i8"), ("desc", "<f4", (self.config.dim,))])

    def _video_key(self, path: Path) -> tuple[str, dict]:
        if not path.is_file():
            raise InputError(str(path), "video file does not exist")
        st = path.stat()
        meta = {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
        text = f"{meta['path']}\0{meta['size']}\0{meta['mtime_ns']}"
        return hashlib.sha256(text.encode()).hexdigest()[:20], meta

    def _load(self, key: str) -> np.ndarray:
        file = self.root / f"{key}.npy"
        if file.is_file():
            try:
                rows = load_npy(file, mmap=False)
                if rows.dtype == self._dtype() and rows.ndim == 1:
                    return rows
                log.warning("%s: unexpected dtype %s, recomputing", file, rows.dtype)
            except (ValueError, OSError) as err:
                log.warning("%s: unreadable (%s), recomputing", file, err)
        return np.zeros(0, self._dtype())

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
        path = Path(path)
        starts = np.asarray(starts, np.int64).reshape(-1)
        key, meta = self._video_key(path)
        rows = self._load(key)
        missing = np.setdiff1d(starts, rows["start"])
        if len(missing):
            rows = self._compute(path, key, meta, rows, missing)
        pos = np.searchsorted(rows["start"], starts)
        return np.ascontiguousarray(rows["desc"][pos])

    def _compute(self, path: Path, key: str, meta: dict, rows: np.ndarray,
                 missing: np.ndarray) -> np.ndarray:
        frames = read_frames(path, self.config.width)
        self.decoded += 1
        n = len(frames)
        if missing[0] < 0 or missing[-1] + self.config.window > n:
            raise InputError(str(path), f"window starts {missing[0]}..{missing[-1]} do not fit "
                             f"its {n} frames (window {self.config.window})")
        new = np.zeros(len(missing), self._dtype())
        new["start"] = missing
        new["desc"] = window_descriptors(frames, missing, self.config)
        self.computed += len(missing)
        merged = np.concatenate([rows, new])
        merged = merged[np.argsort(merged["start"], kind="stable")]
        if not (self.root / "config.json").is_file():
            atomic_write_json(self.root / "config.json", asdict(self.config))
        atomic_save_npy(self.root / f"{key}.npy", merged)
        self._index(key, {**meta, "n_frames": n, "n_windows": len(merged)})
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
