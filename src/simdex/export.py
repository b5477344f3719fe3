"""Export robot episodes and mined human windows as one LeRobot v3.0 dataset (SiMDex §3.3).

    >>> export_lerobot("out/robot", "out/run", "out/lerobot")          # doctest: +SKIP

So that LeRobot- or openpi-based trainers can co-train on the mined data without simdex. The
dataset is written by :func:`simdex.sources.lerobot_write.write_lerobot_v30`; every row is one
30 Hz frame, and the per-frame values are those :mod:`simdex.train.data` trains on:

==================  =========  ==============================================================
feature             dtype      per frame ``t``
==================  =========  ==============================================================
action              f32 (88)   the 88-D action frame (:meth:`ChunkSource.frames_88`): shared
                               42 dims (deltas ``t → t+1``, fingertips), then the 46 robot
                               dims; 0 where masked. A chunk is rows ``t … t+29`` (LeRobot:
                               ``delta_timestamps={"action": [k / 30 for k in range(30)]}``)
mask.action         bool (88)  which action dims are real. Human rows: False on the 46 robot
                               dims, on an invalid hand, and on non-finite values
observation.state   f32 (88)   the frame at ``t`` as the policy sees it: the shared dims with
                               the 12 wrist deltas zeroed (they are row 0 of the chunk to
                               predict), and the robot dims as *measured* (the dataset's
                               ``observation.state``), where ``action`` holds the commanded
                               joints; the state of :meth:`ChunkSource.gather`. Human rows
                               hold fingertips only
mask.state          bool (88)  the mask of ``observation.state``
source              int64      0 robot, 1 human (:data:`simdex.train.data.STREAM_NAMES`)
source_episode      int64      episode id in the robot store or the pool
source_frame        int64      frame index in that source episode
sample_start        bool       a simdex sample starts here: robot, every frame with a full
                               31-frame window; human, the mined window starts
mask.camera         bool       the video frame is real (False: a black placeholder)
``<video_key>``     video      optional: one camera key for both sources (below)
==================  =========  ==============================================================

Masked dims hold 0. Only ``action``, ``observation.*`` and the video key carry LeRobot's
prefixes: LeRobot's ``dataset_to_policy_features`` turns every key starting with
``observation`` into a policy input and every key starting with ``action`` into an output, and
its image handling catches every key containing ``image``; so the masks are named ``mask.*``
(neither trained on nor mistaken for a camera). ``task`` is the episode's instruction
(``meta/tasks.parquet``).

**Human episodes.** Mined windows of the same pool episode that overlap or touch are merged into
one episode covering their union, so no frame is stored twice: duplicated frames would weight
overlaps more in every frame-sampling trainer and in LeRobot's statistics, and would be decoded
and encoded twice. A lone window gives a 31-frame episode (``t … t+30``); ``sample_start`` marks
the mined starts (frames between two overlapping mined starts are samplable starts too; a
trainer that wants exactly the mined samples draws its starts from ``sample_start``, and LeRobot
pads chunks that run past an episode's end, ``action_is_pad``). Robot episodes are exported
whole.

**Human pace.** A teleoperated robot moves a few times slower than an EgoDex subject (the robot
store's fitted speed ratio, ``simdex robot align``), so a human chunk at its own pace holds
several robot chunks' motion. Human episodes are therefore played ``rate`` times slower
(``ExportConfig.human_playback``, "auto" as in ``simdex train``: the speed ratio, 1 where the
store has none): row ``j`` is frame ``start + j / rate`` of the pool episode, fingertips
interpolated between the frames below and above, each wrist delta the frame below's divided by
``rate``, ``source_frame`` the frame below, and the video repeats frames. A 30-row chunk from a
mined start is then what :class:`simdex.train.data.ChunkSource` reads with ``playback=rate``
(exactly where ``rate`` is whole; otherwise the start is the row nearest it). The rate is in
``meta/simdex.json`` (``human_playback``).

**Video.** LeRobot's reader decodes every video key for every episode, so the dataset has one
key (default ``observation.images.head``: the G1 head camera and the EgoDex head-mounted view
are both egocentric) with every episode's frames, letterboxed (aspect kept, black bars) to one
size and re-encoded (mp4v). Robot frames are taken at the store's 30 Hz frame times from the
source video (v2.1 per-episode files or v3.0 shared files at ``from_timestamp``); human frames
are the pool's frames cut to the episode. An episode without a usable video gets black frames
with ``mask.camera`` False (LeRobot decodes a key for every episode, so a frame cannot be
absent); with no video anywhere there is no video key.

**Statistics.** ``meta/stats.json`` (what LeRobot normalises with) is computed over valid
entries only: ``action`` and ``observation.state`` per dim over the rows where ``mask.action``
/ ``mask.state`` is True (a dim valid nowhere gets mean 0, std 1: normalising leaves it as is),
and the video key over the episodes whose ``mask.camera`` is True, so black placeholders count
nowhere. The per-episode statistics (``meta/episodes``) count an episode's masked entries as
draws from those valid-only statistics, so LeRobot's count-weighted re-aggregation after
``lerobot-edit-dataset`` split, merge or delete_episodes keeps ``stats.json`` valid-only (exactly,
for a merge of every episode; a subset's statistics are pulled toward the whole export's by its
masked share, never toward the zeros; :func:`simdex.sources.lerobot_write._fill_masked`).
``meta/simdex.json`` records the inputs (paths, checksums), these conventions and the
same valid-only statistics in :class:`simdex.train.data.NormStats` form (what ``simdex train``
uses).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from simdex.errors import InputError, SimdexError
from simdex.io import sha256_file
from simdex.layout import ACTION_DIM, ACTION_NAMES, FPS, SHARED_DIM, WINDOW
from simdex.store import Store
from simdex.train import data as train_data
from simdex.train.data import HUMAN_STREAM, ROBOT_STREAM, STREAM_NAMES, ChunkSource, NormStats

log = logging.getLogger(__name__)

FORMAT = "simdex-lerobot-export"
VERSION = 1
VIDEO_KEY = "observation.images.head"
_CLAMP = 2  # video frames a clip may run past the end of its file (rounding of durations)


@dataclass(frozen=True)
class ExportConfig:
    """Export settings (recorded in ``meta/simdex.json``).

    Attributes
    ----------
    video : export camera frames where the sources have video
    video_size : (width, height) of the exported frames, both even (mp4v with yuv420p)
    video_key : the one video feature of the dataset
    robot_episodes : robot store episode ids to export, None for all
    overwrite : replace an existing dataset at ``out``
    human_playback : human episodes played this many times slower, to the robot's pace
        (:func:`simdex.train.data.playback_rate`): "auto" (the default, as ``simdex train``)
        is the robot store's fitted speed ratio, 1 where it has none; a number ``>= 1`` is
        used as it is
    """

    video: bool = True
    video_size: tuple[int, int] = (640, 480)
    video_key: str = VIDEO_KEY
    robot_episodes: tuple[int, ...] | None = None
    overwrite: bool = False
    human_playback: float | str = "auto"

    def __post_init__(self):
        w, h = self.video_size
        if w < 2 or h < 2 or w % 2 or h % 2:
            raise SimdexError(f"video_size {self.video_size}: width and height must be even "
                              "and at least 2")
        train_data.check_playback(self.human_playback)


@dataclass(frozen=True)
class Segment:
    """One exported episode: ``length`` frames of store episode ``episode`` from ``start``.

    Attributes
    ----------
    source : ROBOT_STREAM or HUMAN_STREAM
    episode : episode id in its store
    start, length : first frame within the store episode, number of exported rows
    row : the store's global frame row of the first frame
    starts : sample start rows, relative to the segment's first row
    rate : played this many times slower: row ``j`` is store frame ``start + j / rate``
        (1: row ``j`` is frame ``start + j``)
    """

    source: int
    episode: int
    start: int
    length: int
    row: int
    starts: tuple[int, ...]
    rate: float = 1.0

    def slowed(self, rate: float) -> Segment:
        """This segment (at rate 1) played ``rate`` times slower: rows every ``1 / rate``
        frames over the same frames, each start at the row nearest its frame (exact for a
        whole ``rate``)."""
        if rate == 1.0:
            return self
        n = int(np.floor((self.length - 1) * rate + 1e-9)) + 1
        starts = tuple(min(n - 1, int(round(s * rate))) for s in self.starts)
        return Segment(self.source, self.episode, self.start, n, self.row, starts, rate)

    @property
    def frames(self) -> np.ndarray:
        """Store frame (fractional, within the episode) of each exported row ``(length,)``."""
        return self.start + np.arange(self.length) / self.rate


@dataclass
class ExportResult:
    """What :func:`export_lerobot` wrote."""

    root: Path
    info: dict
    n_robot_episodes: int
    n_human_episodes: int
    n_human_windows: int
    n_frames: int
    n_with_video: int


# ---------------------------------------------------------------------------------------------
# Episodes.


def human_segments(pool: Store, samples: np.ndarray) -> list[Segment]:
    """Mined windows → episodes: overlapping or touching windows of a pool episode merged.

    Parameters
    ----------
    pool : the pool the samples belong to
    samples : int64 array of shape (k,), sample ids (any order, duplicates allowed)

    Returns
    -------
    Segments sorted by (pool episode, start); each covers the union of its windows.
    """
    samples = np.unique(np.asarray(samples, dtype=np.int64))
    if not len(samples):
        return []
    ep = pool.sample_episode[samples].astype(np.int64)
    fr = pool.sample_frame(samples).astype(np.int64)
    order = np.lexsort((fr, ep))
    ep, fr = ep[order], fr[order]
    # A new episode where the pool episode changes or a gap opens after the previous window.
    new = np.ones(len(ep), dtype=bool)
    new[1:] = (ep[1:] != ep[:-1]) | (fr[1:] - fr[:-1] > WINDOW)
    bounds = np.append(np.flatnonzero(new), len(ep))
    first = pool.column("first_frame")
    out = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        e, s0 = int(ep[a]), int(fr[a])
        out.append(Segment(HUMAN_STREAM, e, s0, int(fr[b - 1]) + WINDOW - s0,
                           int(first[e]) + s0, tuple(int(f) - s0 for f in fr[a:b])))
    return out


def robot_segments(robot: Store, episodes: Sequence[int] | None = None) -> list[Segment]:
    """Whole robot episodes (all, or ids ``episodes`` in that order) as segments."""
    n_frames, n_samples = robot.column("n_frames"), robot.column("n_samples")
    first = robot.column("first_frame")
    ids = range(robot.n_episodes) if episodes is None else episodes
    out = []
    for e in ids:
        if not 0 <= int(e) < robot.n_episodes:
            raise SimdexError(f"{robot.path}: no robot episode {e} "
                              f"({robot.n_episodes} episodes)")
        out.append(Segment(ROBOT_STREAM, int(e), 0, int(n_frames[e]), int(first[e]),
                           tuple(range(int(n_samples[e])))))
    return out


MASKS = {"action": "mask.action", "observation.state": "mask.state", "video": "mask.camera"}
"""Which mask feature says where each feature is valid (``meta/stats.json`` counts only those)."""


def segment_columns(src: ChunkSource, seg: Segment) -> dict[str, np.ndarray]:
    """The non-video features of one segment's frames (names and meaning: module docstring).

    Returns
    -------
    dict of feature name -> array with ``seg.length`` rows: ``action``, ``mask.action``,
    ``observation.state``, ``mask.state`` (n, 88); ``source``, ``source_episode``,
    ``source_frame`` int64 (n,); ``sample_start`` bool (n,)
    """
    if seg.rate == 1.0:
        frame = seg.start + np.arange(seg.length, dtype=np.int64)
        action, mask = src.frames_88(seg.row - seg.start + frame)     # (n, 88) each
    else:  # between frames: poses interpolated, wrist deltas divided by the rate
        t = seg.row + np.arange(seg.length) / seg.rate
        last = seg.row + int(np.ceil((seg.length - 1) / seg.rate - 1e-9))
        action, mask = src.frames_88_at(t, seg.rate, last)
        frame = seg.start - seg.row + np.floor(t).astype(np.int64)  # the frame at or below
    state_mask = mask & ~train_data.MOTION_DIMS  # the deltas masked (d_t is the next action)
    rows = seg.row - seg.start + frame
    state = np.where(state_mask, src.state_88(rows, action), 0.0).astype(np.float32)
    start = np.zeros(seg.length, dtype=bool)
    start[list(seg.starts)] = True
    return {"action": action, "mask.action": mask, "observation.state": state,
            "mask.state": state_mask, "source": np.full(seg.length, seg.source, np.int64),
            "source_episode": np.full(seg.length, seg.episode, np.int64),
            "source_frame": frame, "sample_start": start}


def dim_names(robot_names: list[str] | None = None) -> list[str]:
    """The 88 dims' names: the shared dims' (:data:`simdex.layout.ACTION_NAMES`), then the robot
    dims by their joints where the robot store knows them (``robot_names``, from the dataset's
    ``info.json`` or the embodiment's joint map), ``robot.NN`` for the padding."""
    names = list(ACTION_NAMES)
    for k, n in enumerate((robot_names or [])[:ACTION_DIM - SHARED_DIM]):
        names[SHARED_DIM + k] = n if n not in names else f"robot.{n}"  # unique names
    return names


def features(video_key: str | None, video_size: tuple[int, int],
             robot_names: dict[str, list[str]] | None = None) -> dict[str, dict]:
    """The dataset's features in ``info.json`` form (the video key only when given);
    ``robot_names`` (``{"action": [...], "state": [...]}``) names the robot dims."""
    rn = robot_names or {}
    act, st = dim_names(rn.get("action")), dim_names(rn.get("state") or rn.get("action"))
    ft: dict[str, dict] = {
        "action": {"dtype": "float32", "shape": [88], "names": act},
        "mask.action": {"dtype": "bool", "shape": [88], "names": act},
        "observation.state": {"dtype": "float32", "shape": [88], "names": st},
        "mask.state": {"dtype": "bool", "shape": [88], "names": st},
        "source": {"dtype": "int64", "shape": [1], "names": None},
        "source_episode": {"dtype": "int64", "shape": [1], "names": None},
        "source_frame": {"dtype": "int64", "shape": [1], "names": None},
        "sample_start": {"dtype": "bool", "shape": [1], "names": None},
    }
    if video_key:
        w, h = video_size
        ft["mask.camera"] = {"dtype": "bool", "shape": [1], "names": None}
        ft[video_key] = {"dtype": "video", "shape": [h, w, 3],
                         "names": ["height", "width", "channels"]}
    return ft


# ---------------------------------------------------------------------------------------------
# Video.


@dataclass(frozen=True)
class _Clip:
    """Where a segment's frames are: ``path``, frame indices ``(n,)`` into it."""

    path: Path
    frames: np.ndarray


def _all_clips(srcs: dict[int, ChunkSource], segs: list[Segment]) -> list[_Clip | None]:
    """The clip of every segment, in order (columns read once per store)."""
    clips: list[_Clip | None] = [None] * len(segs)
    for k, src in srcs.items():
        idx = [i for i, s in enumerate(segs) if s.source == k]
        for i, c in zip(idx, _clips(src.store, [segs[i] for i in idx]), strict=True):
            clips[i] = c
    return clips


def _clips(store: Store, segs: list[Segment]) -> list[_Clip | None]:
    """The video frames of each segment of ``store``, or None where it has no usable video."""
    video, meta = store.column("video"), store.column("metadata")
    root = Path(store.manifest.get("source_root") or "")
    return [_clip(store, s, root / str(video[s.episode]) if video[s.episode] else None,
                  json.loads(meta[s.episode] or "{}")) for s in segs]


def _clip(store: Store, seg: Segment, path: Path | None, meta: dict) -> _Clip | None:
    """Store frame times → video frames (``meta["video_from"]`` s into the file)."""
    from simdex.video import video_info

    if path is None:
        return None
    try:
        info = video_info(path)
    except InputError as e:
        log.warning("%s; episode %d of %s exported without video", e, seg.episode, store.path)
        return None
    fps = info.fps if info.fps > 0 else FPS
    t = float(meta.get("video_from", 0.0)) + seg.frames / FPS
    frames = np.round(t * fps).astype(np.int64)
    if frames[-1] >= info.n_frames + _CLAMP:
        log.warning("%s: %d frames, episode %d of %s needs frame %d; exported without video",
                    path, info.n_frames, seg.episode, store.path, frames[-1])
        return None
    return _Clip(path, np.minimum(frames, info.n_frames - 1))


def _letterbox(clip: _Clip, size: tuple[int, int]) -> np.ndarray:
    """The clip's frames fitted into ``size`` with black bars: uint8 (n, H, W, 3) RGB."""
    from simdex.video import read_clip, video_info

    W, H = size
    info = video_info(clip.path)
    s = min(W / info.width, H / info.height)
    fw, fh = max(1, round(info.width * s)), max(1, round(info.height * s))
    lo = int(clip.frames[0])
    raw = read_clip(clip.path, lo, int(clip.frames[-1]) - lo + 1, size=(fw, fh), gray=False)
    out = np.zeros((len(clip.frames), H, W, 3), dtype=np.uint8)
    y, x = (H - fh) // 2, (W - fw) // 2
    out[:, y:y + fh, x:x + fw] = raw[clip.frames - lo]
    return out


class _VideoFailed(Exception):
    def __init__(self, index: int, error: InputError):
        super().__init__(str(error))
        self.index, self.error = index, error


class _Videos(Sequence):
    """Each episode's frames, decoded only when the writer reaches it (one in memory)."""

    def __init__(self, clips: list[_Clip | None], lengths: list[int], size: tuple[int, int]):
        self.clips, self.lengths, self.size = clips, lengths, size

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, i: int) -> np.ndarray:
        clip = self.clips[i]
        if clip is None:
            W, H = self.size
            return np.zeros((self.lengths[i], H, W, 3), dtype=np.uint8)
        try:
            return _letterbox(clip, self.size)
        except InputError as e:
            raise _VideoFailed(i, e) from e


# ---------------------------------------------------------------------------------------------
# The export.


def _norm_stats(robot: ChunkSource, segs: list[Segment], human: ChunkSource | None) -> dict:
    """Valid-only statistics of the exported robot episodes' and mined samples' chunks."""
    first = robot.store.column("first_sample")
    ids = [first[s.episode] + np.asarray(s.starts, dtype=np.int64)
           for s in segs if s.source == ROBOT_STREAM]
    srcs = [ChunkSource(robot.store, np.concatenate(ids))] if ids else []
    if human is not None and len(human):
        srcs.append(human)
    return NormStats.compute(srcs).to_dict() if srcs else {}


def _metadata(robot: Store, run: Path | None, pool: Store | None, cfg: ExportConfig,
              segs: list[Segment], video_key: str | None, norm: dict, rate: float) -> dict:
    inputs = {"robot": {"path": str(robot.path.resolve()),
                        "manifest_sha256": sha256_file(robot.path / "manifest.json")}}
    if run is not None and pool is not None:
        inputs["run"] = {"path": str(run.resolve()),
                         "mined_sha256": sha256_file(run / "mined.parquet")}
        inputs["pool"] = {"path": str(pool.path.resolve()),
                          "manifest_sha256": sha256_file(pool.path / "manifest.json")}
    human = [s for s in segs if s.source == HUMAN_STREAM]
    return {
        "format": FORMAT, "version": VERSION, "config": asdict(cfg), "inputs": inputs,
        "source_codes": {name: i for i, name in enumerate(STREAM_NAMES)},
        "action_names": dim_names((robot.manifest.get("settings", {}).get("robot_names") or {})
                                  .get("action")), "shared_dims": [0, 42], "robot_dims": [42, 88],
        "state": "observation.state = action at t with the 12 wrist-delta dims masked; "
                 "mask.state its mask",
        "masks": {"action": "mask.action", "observation.state": "mask.state",
                  "camera": "mask.camera"},
        "stats": "meta/stats.json over valid entries only (masked dims and placeholder "
                 "frames excluded)",
        "placeholder": "masked dims hold 0",
        "human_episodes": "mined windows (31 frames t..t+30) of one pool episode that overlap "
                          "or touch, merged into one episode; sample_start marks mined starts",
        "human_playback": {
            "rate": rate,
            "rule": "human episodes played `rate` times slower, to the robot's pace: row j of "
                    "a human episode is frame first + j / rate of its pool episode (fingertips "
                    "interpolated between the frames below and above, each wrist delta the "
                    "frame below's divided by rate; source_frame is the frame below); a mined "
                    "start is the row nearest it (exact where rate is whole); rate 1: as "
                    "recorded"},
        "video": {"key": video_key, "size": list(cfg.video_size), "fit": "letterbox",
                  "missing": "black frames with mask.camera False"},
        "counts": {"robot_episodes": len(segs) - len(human), "human_episodes": len(human),
                   "human_windows": sum(len(s.starts) for s in human),
                   "frames": sum(s.length for s in segs)},
        "norm_stats": norm,
    }


_README = """# simdex export: robot episodes + mined human windows (LeRobot v3.0)

Written by `simdex export lerobot`. Every row is one 30 Hz frame. `action` and
`observation.state` are 88-D (names in `meta/info.json`); `mask.action` / `mask.state` say which
dims are real (masked dims hold 0). `source` is 0 for robot rows and 1 for human rows; human
rows never supervise the 46 robot dims (42-87). Train with a masked loss
`sum(m * err) / sum(m)`. Conventions, inputs and valid-only normalisation statistics:
`meta/simdex.json`.
"""


def export_lerobot(robot: str | Path | Store, human: str | Path | None, out: str | Path,
                   pool: str | Path | None = None, config: ExportConfig | None = None,
                   progress=None) -> ExportResult:
    """Write robot episodes and a run's mined human windows as one LeRobot v3.0 dataset.

    Parameters
    ----------
    robot : robot store (path or open store)
    human : mined (or random) run directory with ``mined.parquet``; None for robot only
    out : the dataset folder to create
    pool : the run's pool (default: the pool named in the run's ``run.json``)
    config : settings (:class:`ExportConfig`)
    progress : called as ``progress(episodes_done, episodes)`` while episodes are written

    Returns
    -------
    ExportResult

    Raises
    ------
    SimdexError
        When ``robot`` is not a robot store, an episode id is out of range, ``out`` exists
        without ``overwrite``, or there is nothing to export. An unreadable video is logged and
        its episode exported with placeholder frames.
    """
    from simdex.robot.store import RobotStore
    from simdex.sources.lerobot_write import write_lerobot_v30

    cfg = config or ExportConfig()
    robot = robot if isinstance(robot, Store) else RobotStore.open(robot)
    if robot.mask is None or robot.robot is None:
        raise SimdexError(f"{robot.path}: not a robot store (no frames/robot.npy, mask.npy)")
    srcs: dict[int, ChunkSource] = {ROBOT_STREAM: ChunkSource(robot)}
    segs = robot_segments(robot, cfg.robot_episodes)
    pool_store, run = None, None
    rate = 1.0
    if human is not None:
        run = Path(human)
        pool_store, samples = train_data.load_mined(run, pool)
        rate = train_data.playback_rate(robot, cfg.human_playback)
        srcs[HUMAN_STREAM] = ChunkSource(pool_store, samples, playback=rate)
        segs += [s.slowed(rate) for s in human_segments(pool_store, samples)]
    if not segs:
        raise SimdexError(f"nothing to export: no robot episodes and no mined windows ({out})")
    episodes = [segment_columns(srcs[s.source], s) for s in segs]
    instr = {k: src.store.column("instruction") for k, src in srcs.items()}
    tasks = [str(instr[s.source][s.episode]) for s in segs]
    clips = _all_clips(srcs, segs) if cfg.video else [None] * len(segs)
    norm = _norm_stats(srcs[ROBOT_STREAM], segs, srcs.get(HUMAN_STREAM))
    while True:
        key = cfg.video_key if any(c is not None for c in clips) else None
        for ep, c in zip(episodes, clips, strict=True):
            if key:
                ep["mask.camera"] = np.full(len(ep["action"]), c is not None)
        meta = _metadata(robot, run, pool_store, cfg, segs, key, norm, rate)
        extra = {"meta/simdex.json": (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode(),
                 "README.md": _README.encode()}
        videos = {key: _Videos(clips, [s.length for s in segs], cfg.video_size)} if key else None
        try:
            names = robot.manifest.get("settings", {}).get("robot_names")
            info = write_lerobot_v30(out, episodes, features(key, cfg.video_size, names), FPS,
                                     tasks,
                                     videos=videos, robot_type=robot.manifest.get(
                                         "settings", {}).get("embodiment"),
                                     extra_files=extra, overwrite=cfg.overwrite,
                                     progress=progress, masks=MASKS)
            break
        except _VideoFailed as e:  # rare: the container opened but decoding failed
            log.warning("%s; episode %d exported without video", e.error, e.index)
            clips[e.index] = None
    human_segs = [s for s in segs if s.source == HUMAN_STREAM]
    return ExportResult(root=Path(out), info=info, n_robot_episodes=len(segs) - len(human_segs),
                        n_human_episodes=len(human_segs),
                        n_human_windows=sum(len(s.starts) for s in human_segs),
                        n_frames=sum(s.length for s in segs),
                        n_with_video=sum(c is not None for c in clips))
