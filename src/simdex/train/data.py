"""Training data: robot and mined human samples in one 88-D action space (SiMDex §3.3).

An item is the observation at frame ``t`` and the action chunk, rows ``t … t+29``:

- **robot** samples: the 88-D action of a frame is ``concat(action[:, :42], robot)`` with the
  store's ``mask``; every dim the robot has is supervised.
- **human** samples: the 42 shared dims come from the pool, masked where a hand is invalid
  (:meth:`simdex.store.Store.shared_mask`); the 46 robot-specific dims are zero placeholders and
  always masked.

The proprio state is the 88-D action frame at ``t`` with its mask, except the 12 wrist-delta
dims (:data:`MOTION_DIMS`): ``d_t`` is the motion from ``t`` to ``t+1``, i.e. the first row of
the chunk being predicted, so the state holds the **last** motion ``d_{t-1}`` instead (masked at
an episode's first frame), which no row of the chunk contains. The rest is the fingertip
positions (human and robot) and the robot-specific dims (the robot's own measured
``observation.state``). A human state therefore carries the fingertips, the last wrist motion
and zeros. (A LeRobot export's ``observation.state`` keeps the deltas masked instead:
:mod:`simdex.export`; its policies take history through their own observation steps.)

Two streams, robot and human, are drawn by :class:`StreamSampler` with independent weights.
Normalisation statistics (:class:`NormStats`) are per dim over valid entries only.

**Target** (:data:`TARGETS`). ``"absolute"`` regresses the chunk as it is. ``"relative"`` (the
default of ``simdex train``) regresses it relative to the held state: ``a_{t+k} − s_t`` on every
dim the state carries (fingertips, robot joints: commanded minus measured), the wrist deltas as
they are (they are already motion). A policy that outputs the target's mean then predicts the
held state, so it starts from that trivial predictor instead of having to learn the identity
from a few demonstrations. Entries whose state is not valid are left out of a relative target.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simdex.errors import InputError, SimdexError
from simdex.layout import ACTION_DIM, FPS, HORIZON, SHARED_DIM, delta_slice
from simdex.store import Store

log = logging.getLogger(__name__)

ROBOT_STREAM, HUMAN_STREAM = 0, 1
STREAM_NAMES = ("robot", "human")
MOTION_DIMS = np.zeros(ACTION_DIM, dtype=bool)
MOTION_DIMS[delta_slice(0)] = MOTION_DIMS[delta_slice(1)] = True
"""The 12 wrist-delta dims: motion, not a pose; in the state they hold the last motion
``d_{t-1}`` (``d_t`` is the target's row 0), and a relative target keeps them as they are."""
TARGETS = ("absolute", "relative")
"""What the policy regresses: the chunk itself, or the chunk relative to the held state."""


def held_state(state: np.ndarray) -> np.ndarray:
    """The held-state prediction ``(B, 88)`` of states ``(B, 88)``: the pose dims held, the
    wrist still (0 on :data:`MOTION_DIMS`)."""
    return np.where(MOTION_DIMS, 0.0, state).astype(np.float32)


def relative_chunk(actions: np.ndarray, mask: np.ndarray, state: np.ndarray,
                   state_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The chunk relative to the held state.

    Parameters
    ----------
    actions : float array of shape (B, 30, 88), 0 where masked
    mask : bool array of shape (B, 30, 88)
    state : float array of shape (B, 88), 0 where masked
    state_mask : bool array of shape (B, 88)

    Returns
    -------
    residual : float32 array of shape (B, 30, 88)   ``a − s`` on the pose dims, ``a`` on the
        wrist-delta dims (:data:`MOTION_DIMS`); 0 where masked
    mask : bool array of shape (B, 30, 88)          ``mask`` less the entries whose state dim
        is not valid (no held value to be relative to)
    """
    keep = mask & (state_mask | MOTION_DIMS)[:, None, :]
    held = held_state(state)[:, None, :]
    return np.where(keep, actions - held, 0.0).astype(np.float32), keep


@dataclass
class Batch:
    """A batch of items in original units (numpy).

    Attributes
    ----------
    actions : float32 array of shape (B, 30, 88)   0 where masked
    mask : bool array of shape (B, 30, 88)
    state : float32 array of shape (B, 88)         0 where masked
    state_mask : bool array of shape (B, 88)
    lang : float32 array of shape (B, 384)
    source : uint8 array of shape (B,)             ROBOT_STREAM or HUMAN_STREAM
    image : uint8 array of shape (B, 3, S, S), or None when images are off
    image_valid : bool array of shape (B,), or None
    """

    actions: np.ndarray
    mask: np.ndarray
    state: np.ndarray
    state_mask: np.ndarray
    lang: np.ndarray
    source: np.ndarray
    image: np.ndarray | None = None
    image_valid: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)

    @staticmethod
    def concat(parts: list[Batch]) -> Batch:
        def cat(name: str) -> np.ndarray | None:
            vals = [getattr(p, name) for p in parts]
            return None if any(v is None for v in vals) else np.concatenate(vals)

        names = ("actions", "mask", "state", "state_mask", "lang", "source", "image",
                 "image_valid")
        return Batch(**{n: cat(n) for n in names})


def check_playback(setting: float | str, name: str = "human_playback") -> None:
    """Refuse a playback setting that is neither "auto" nor a finite number ``>= 1``."""
    if setting == "auto":
        return
    if isinstance(setting, (bool, str)) or not (np.isfinite(float(setting))
                                                and float(setting) >= 1.0):
        raise SimdexError(f"{name} must be 'auto' or a number >= 1, not {setting!r}")


def playback_rate(robot: Store, setting: float | str = "auto") -> float:
    """The rate human windows are played at for ``robot``: ``setting`` itself (a number
    ``>= 1``), or under "auto" the robot store's fitted speed ratio (``simdex robot align``; at
    least 1, and 1 where the store has no alignment). A teleoperated robot moves a few times
    slower than an EgoDex subject, so a human chunk at its own pace holds several robot
    chunks' motion."""
    check_playback(setting)
    if setting != "auto":
        return float(setting)
    ratio = (robot.manifest.get("alignment") or {}).get("speed_ratio")
    return max(1.0, float(ratio)) if ratio else 1.0


class ChunkSource:
    """The samples of one stream: a robot store, or a pool restricted to some sample ids.

    Parameters
    ----------
    store : an open robot or pool :class:`Store`
    samples : int64 array of shape (n,), sample ids; None for all of the store's samples
    images : also read the camera frame at ``t`` where the episode has video (off by default)
    image_size : side of the square frames, pixels
    playback : ≥ 1; each window played this many times slower (the chunk's step k is frame
        ``t + k / playback``, poses interpolated linearly, per-step wrist motion divided by it).
        A human moves a few times faster than a teleoperated robot (``simdex robot align``'s
        speed ratio), so a human chunk at its own pace covers several robot chunks' motion.
    """

    def __init__(self, store: Store, samples: np.ndarray | None = None, images: bool = False,
                 image_size: int = 64, playback: float = 1.0):
        if not (np.isfinite(playback) and playback >= 1.0):
            raise SimdexError(f"playback must be a number >= 1, not {playback}")
        self.playback = float(playback)
        self.store = store
        self.samples = (np.arange(store.n_samples, dtype=np.int64) if samples is None
                        else np.asarray(samples, dtype=np.int64))
        self.is_robot = store.robot is not None and store.mask is not None
        self.images = images
        self.image_size = image_size
        self._video = None

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def stream(self) -> int:
        return ROBOT_STREAM if self.is_robot else HUMAN_STREAM

    def frames_88(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """88-D action and mask of frames ``rows`` (any shape ``S``): ``(*S, 88)`` each."""
        st = self.store
        a = np.zeros(rows.shape + (ACTION_DIM,), dtype=np.float32)
        a[..., :SHARED_DIM] = st.action[rows]
        if self.is_robot:
            a[..., SHARED_DIM:] = st.robot[rows]
            m = np.asarray(st.mask[rows], dtype=bool)
        else:
            m = np.zeros(rows.shape + (ACTION_DIM,), dtype=bool)
            m[..., :SHARED_DIM] = st.shared_mask(rows)
        m &= np.isfinite(a)  # a non-finite value is a missing value
        a[~m] = 0.0
        return a, m

    def state_88(self, rows: np.ndarray, frame_88: np.ndarray) -> np.ndarray:
        """The 88-D state ``(k, 88)`` of frames ``rows (k,)`` from their 88-D action frames:
        the shared dims as they are (:meth:`gather` puts the last motion on the deltas) and,
        for a robot, the robot dims as *measured* (``robot_state``), never the commanded joints
        the chunk's first row holds. Stores written before ``robot_state`` keep the action."""
        st = self.store
        out = np.array(frame_88, dtype=np.float32, copy=True)
        if self.is_robot and st.robot_state is not None:
            out[:, SHARED_DIM:] = np.nan_to_num(np.asarray(st.robot_state[rows], np.float32))
        return out

    def gather(self, idx: np.ndarray) -> Batch:
        """Items ``idx`` ``(k,)`` (positions in this source, not sample ids) as a :class:`Batch`."""
        samples = self.samples[np.asarray(idx, dtype=np.int64)]
        rows = self.store.sample_start[samples][:, None] + np.arange(HORIZON)  # (k, 30)
        if self.playback == 1.0:
            actions, mask = self.frames_88(rows)                                # (k, 30, 88)
        else:
            actions, mask = self._slowed(rows[:, :1])
        state = self.state_88(rows[:, 0], actions[:, 0])                       # (k, 88)
        state_mask = mask[:, 0] & ~MOTION_DIMS
        # the last motion d_{t-1}, where frame t-1 belongs to the episode
        first = self.store.sample_frame(samples) == 0                          # (k,)
        prev, prev_mask = self.frames_88(np.where(first, rows[:, 0], rows[:, 0] - 1))
        moved = prev_mask & MOTION_DIMS & ~first[:, None]
        state[moved] = prev[moved] / self.playback
        state_mask |= moved
        state = np.where(state_mask, state, 0.0).astype(np.float32)
        lang = self.store.embeddings[self.store.sample_instruction(samples)]   # (k, 384)
        batch = Batch(actions, mask, state, state_mask, np.asarray(lang, dtype=np.float32),
                      np.full(len(samples), self.stream, dtype=np.uint8))
        if self.images:
            batch.image, batch.image_valid = self._frames(samples)
        return batch

    def _slowed(self, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chunks ``(k, 30, 88)`` and masks from frames ``start`` ``(k, 1)`` played
        ``playback`` times slower: they stay inside the sample's own 31 frames."""
        return self.frames_88_at(start + np.arange(HORIZON) / self.playback, self.playback)

    def frames_88_at(self, t: np.ndarray, rate: float, last: np.ndarray | int | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """88-D frames and masks ``(*S, 88)`` at fractional frame rows ``t`` (any shape ``S``)
        of a timeline played ``rate`` times slower: poses interpolated linearly between the
        rows below and above, each wrist delta (the motion of one frame step) the row
        below's divided by ``rate``. ``last`` caps the row above (an episode's last row)."""
        lo = np.floor(t).astype(np.int64)
        w = (t - lo)[..., None].astype(np.float32)
        a0, m0 = self.frames_88(lo)
        a1, m1 = self.frames_88(lo + 1 if last is None else np.minimum(lo + 1, last))
        a = (1 - w) * a0 + w * a1
        # a delta is the motion of one frame step: at 1/rate of a step, 1/rate of it
        a[..., MOTION_DIMS] = a0[..., MOTION_DIMS] / rate
        m = m0 & np.where(w > 0, m1, True)
        return np.where(m, a, 0.0).astype(np.float32), m

    def _frames(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._video is None:
            self._video = VideoFrames(self.store, self.image_size)
        return self._video.read(self.store.sample_episode[samples],
                                self.store.sample_frame(samples))


class ChunkDataset:
    """A map-style PyTorch dataset over one :class:`ChunkSource`; items are dicts of arrays.

    The trainer gathers whole batches with :meth:`ChunkSource.gather` instead (one memory-mapped
    gather per batch); this class is for users who want a ``torch.utils.data.DataLoader``.
    """

    def __init__(self, source: ChunkSource):
        self.source = source

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        b = self.source.gather(np.array([i]))
        return {k: v[0] for k, v in vars(b).items() if v is not None}


class VideoFrames:
    """Camera frames of a store's episodes as small square RGB images.

    Video paths are relative to the store's ``source_root``. Each episode's video is decoded
    once at the small size (PyAV, :func:`simdex.video.read_frames`) and the last ``max_open``
    episodes are kept. An episode without video, or whose video cannot be read, gives a black
    frame with ``valid`` False (logged once per file).
    """

    def __init__(self, store: Store, size: int, max_open: int = 8):
        self.store, self.size, self.max_open = store, size, max_open
        self.video = store.column("video")
        self.root = Path(store.manifest.get("source_root") or store.path)
        self._open: dict[int, np.ndarray] = {}
        self._fps: dict[int, float] = {}
        self._bad: set[int] = set()

    def read(self, episodes: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``(k, 3, S, S)`` uint8 and validity ``(k,)`` bool of (episode, frame) pairs."""
        out = np.zeros((len(episodes), 3, self.size, self.size), dtype=np.uint8)
        valid = np.zeros(len(episodes), dtype=bool)
        for i, (e, t) in enumerate(zip(episodes.tolist(), frames.tolist(), strict=True)):
            img = self._frame(e, t)
            if img is not None:
                out[i], valid[i] = img, True
        return out, valid

    def _frame(self, e: int, t: int) -> np.ndarray | None:
        frames = self._episode(e)
        if frames is None:
            return None
        fps = self._fps.get(e) or FPS
        i = round(t * fps / FPS)  # stores are 30 Hz
        return frames[i].transpose(2, 0, 1) if 0 <= i < len(frames) else None

    def _episode(self, e: int) -> np.ndarray | None:
        """(n, S, S, 3) uint8 frames of episode ``e``'s video, or None."""
        from simdex.errors import InputError
        from simdex.video import read_frames, video_info

        if e in self._open:
            return self._open[e]
        if not self.video[e] or e in self._bad:
            return None
        path = Path(self.video[e])
        path = path if path.is_absolute() else self.root / path
        try:
            self._fps[e] = video_info(path).fps
            frames = read_frames(path, (self.size, self.size), gray=False)
        except InputError as err:
            log.warning("%s: cannot read video of episode %d (%s); its frames are masked",
                        path, e, err.reason)
            self._bad.add(e)
            return None
        if len(self._open) >= self.max_open:
            self._open.pop(next(iter(self._open)))
        self._open[e] = frames
        return frames


# ---------------------------------------------------------------------------------------------
# Normalisation.


@dataclass
class NormStats:
    """Per-dim mean and std over valid entries only: of the 88-D frames (the state's
    normalisation) and of the policy's regression target.

    Over the distinct chunk frames of the sources given: ``simdex train`` passes the robot
    stream only (``TrainConfig.norm = "robot"``), so every arm of a comparison that shares the
    robot data (robot only, + random, + mined) is normalised alike; ``"pooled"`` passes every
    stream, unweighted by the stream weights (the first wave's rule). Dims with no
    valid entries get mean 0 and std 1; so do (std only) constant dims, which would otherwise be
    divided by ~0. With ``target = "relative"`` the target's statistics are those of
    :func:`relative_chunk` over the sources' windows; with ``"absolute"`` they are the frames'.

    Attributes
    ----------
    mean, std : float32 arrays of shape (88,)   of the frames (the state)
    count : int64 array of shape (88,)   valid entries seen per dim
    target : "absolute" or "relative" (:data:`TARGETS`)
    target_mean, target_std : float32 arrays of shape (88,)   of the regression target
    """

    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray
    target: str = "absolute"
    target_mean: np.ndarray | None = None
    target_std: np.ndarray | None = None

    def __post_init__(self):
        if self.target not in TARGETS:
            raise SimdexError(f"target must be one of {TARGETS}, not {self.target!r}")
        if self.target_mean is None:
            self.target_mean, self.target_std = self.mean, self.std

    @classmethod
    def compute(cls, sources: list[ChunkSource], max_frames: int = 1_000_000,
                block: int = 65536, target: str = "absolute",
                max_windows: int = 100_000) -> NormStats:
        """Statistics over the distinct frames the sources' action chunks cover.

        Each source contributes at most ``max_frames`` frames (an even, deterministic stride);
        a relative target's statistics come from at most ``max_windows`` windows per source,
        chosen the same way.
        """
        acc = _Moments()
        for src in sources:
            rows = _covered_frames(src)
            if len(rows) > max_frames:
                rows = rows[np.linspace(0, len(rows) - 1, max_frames).astype(np.int64)]
            for i in range(0, len(rows), block):
                acc.add(*src.frames_88(rows[i:i + block]))  # (b, 88) each, 0 where masked
        mean, std, n = acc.result()
        if target != "relative":
            return cls(mean, std, n, target)
        tacc = _Moments()
        for src in sources:
            idx = np.arange(len(src))
            if len(idx) > max_windows:
                idx = idx[np.linspace(0, len(idx) - 1, max_windows).astype(np.int64)]
            for i in range(0, len(idx), 4096):
                b = src.gather(idx[i:i + 4096])
                r, m = relative_chunk(b.actions, b.mask, b.state, b.state_mask)
                tacc.add(r.reshape(-1, ACTION_DIM), m.reshape(-1, ACTION_DIM))
        tmean, tstd, _ = tacc.result()
        return cls(mean, std, n, target, tmean, tstd)

    def normalize(self, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``(x − mean) / std`` ``(..., 88)`` float32 of frames (the state); masked entries 0."""
        return np.where(mask, (x - self.mean) / self.std, 0.0).astype(np.float32)

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        """Original units ``(..., 88)`` float32 of normalised frames ``x``."""
        return (np.asarray(x, dtype=np.float32) * self.std + self.mean).astype(np.float32)

    def encode_chunk(self, actions: np.ndarray, mask: np.ndarray, state: np.ndarray,
                     state_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The normalised regression target of chunks.

        Parameters
        ----------
        actions, mask : arrays of shape (B, 30, 88), original units
        state, state_mask : arrays of shape (B, 88), original units

        Returns
        -------
        target : float32 array of shape (B, 30, 88), 0 where masked
        mask : bool array of shape (B, 30, 88) of the entries supervised
        """
        if self.target == "relative":
            actions, mask = relative_chunk(actions, mask, state, state_mask)
        y = np.where(mask, (actions - self.target_mean) / self.target_std, 0.0)
        return y.astype(np.float32), mask

    def decode_chunk(self, y: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Action chunks in original units of normalised targets.

        Parameters
        ----------
        y : float array of shape (..., B, 30, 88)   normalised targets (leading dims, e.g. K
            samples, broadcast)
        state : float array of shape (B, 88)        the held state, original units

        Returns
        -------
        float32 array of the shape of ``y``
        """
        a = np.asarray(y, dtype=np.float32) * self.target_std + self.target_mean
        if self.target == "relative":
            a = a + held_state(state)[:, None, :]
        return a.astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"mean": self.mean.tolist(), "std": self.std.tolist(),
                             "count": self.count.tolist(), "target": self.target}
        if self.target != "absolute":
            d.update(target_mean=self.target_mean.tolist(), target_std=self.target_std.tolist())
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormStats:
        def arr(key: str) -> np.ndarray | None:
            return np.array(d[key], dtype=np.float32) if key in d else None

        # files written before targets existed are absolute
        return cls(arr("mean"), arr("std"), np.array(d["count"], dtype=np.int64),
                   d.get("target", "absolute"), arr("target_mean"), arr("target_std"))


class _Moments:
    """Running per-dim sums of valid entries (float64)."""

    def __init__(self):
        self.s1, self.s2 = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
        self.n = np.zeros(ACTION_DIM, dtype=np.int64)

    def add(self, a: np.ndarray, m: np.ndarray) -> None:
        """Rows ``a`` ``(b, 88)`` (0 where masked) with their mask ``m`` ``(b, 88)``."""
        a = a.astype(np.float64)
        self.s1 += a.sum(0)
        self.s2 += (a * a).sum(0)
        self.n += m.sum(0)

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.n
        mean = np.where(n > 0, self.s1 / np.maximum(n, 1), 0.0)
        var = np.where(n > 1, self.s2 / np.maximum(n, 1) - mean**2, 1.0)
        std = np.sqrt(np.maximum(var, 0.0))
        std = np.where(std < 1e-6, 1.0, std)
        return mean.astype(np.float32), std.astype(np.float32), n


def _covered_frames(src: ChunkSource) -> np.ndarray:
    """Sorted distinct frame rows ``(f,)`` int64 of all the source's action chunks."""
    starts = np.unique(src.store.sample_start[src.samples])
    # Difference array: distinct starts put at most one +1 and one -1 on a row, and at most 30
    # chunks overlap, so int8 holds it (1 byte per frame of the store).
    cover = np.zeros(src.store.n_frames + HORIZON, dtype=np.int8)
    cover[starts] += 1
    cover[starts + HORIZON] -= 1
    return np.flatnonzero(np.cumsum(cover[:src.store.n_frames], dtype=np.int8) > 0)


# ---------------------------------------------------------------------------------------------
# Two weighted streams.


class StreamSampler:
    """Seeded, resumable sampling of batches from weighted streams.

    Each batch element picks a stream with probability proportional to its weight (from a
    generator seeded by ``(seed, step)``); within a stream, items come from a permutation seeded
    by ``(seed, stream, epoch)``, reshuffled each epoch. The whole state is a few integers, saved
    in checkpoints, so a resumed run draws exactly the batches an uninterrupted one would.

    Parameters
    ----------
    sizes : items per stream, e.g. ``[n_robot, n_human]``
    weights : non-negative weight per stream; a stream with no items gets weight 0
    seed : int
    """

    def __init__(self, sizes: list[int], weights: list[float], seed: int):
        if len(sizes) != len(weights):
            raise SimdexError(f"sampler: {len(sizes)} streams but {len(weights)} weights")
        w = np.array([wt if n > 0 else 0.0 for n, wt in zip(sizes, weights, strict=True)])
        if (w < 0).any() or not np.isfinite(w).all() or w.sum() <= 0:
            raise SimdexError(f"sampler: weights {weights} for stream sizes {sizes} leave "
                              "nothing to sample")
        self.sizes, self.prob, self.seed = list(sizes), w / w.sum(), int(seed)
        self.weights = [float(x) for x in weights]
        self.step = 0
        self.epoch = [0] * len(sizes)
        self.cursor = [0] * len(sizes)

    def next_indices(self, batch_size: int) -> list[np.ndarray]:
        """Item positions ``(k_s,)`` int64 per stream for the next batch; ``Σ k_s = batch_size``."""
        rng = np.random.default_rng([self.seed, 7919, self.step])
        choice = rng.choice(len(self.sizes), size=batch_size, p=self.prob)
        out = [self._take(s, int((choice == s).sum())) for s in range(len(self.sizes))]
        self.step += 1
        return out

    def _take(self, s: int, k: int) -> np.ndarray:
        got: list[np.ndarray] = []
        while k > 0:
            perm = np.random.default_rng([self.seed, s, self.epoch[s]]).permutation(self.sizes[s])
            part = perm[self.cursor[s]:self.cursor[s] + k]
            got.append(part)
            k -= len(part)
            self.cursor[s] += len(part)
            if self.cursor[s] == self.sizes[s]:
                self.epoch[s], self.cursor[s] = self.epoch[s] + 1, 0
        return np.concatenate(got) if got else np.zeros(0, dtype=np.int64)

    def state_dict(self) -> dict[str, Any]:
        return {"sizes": self.sizes, "weights": self.weights, "seed": self.seed,
                "step": self.step, "epoch": list(self.epoch), "cursor": list(self.cursor)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["sizes"] != self.sizes or state["weights"] != self.weights \
                or state["seed"] != self.seed:
            raise SimdexError(f"sampler state is for streams {state['sizes']} weights "
                              f"{state['weights']} seed {state['seed']}, not {self.sizes} "
                              f"{self.weights} {self.seed}")
        self.step, self.epoch, self.cursor = state["step"], state["epoch"], state["cursor"]


def draw_batch(sources: list[ChunkSource | None], indices: list[np.ndarray]) -> Batch:
    """Gather the sampler's ``indices`` from their streams into one batch (streams in order)."""
    parts = [src.gather(idx) for src, idx in zip(sources, indices, strict=True)
             if src is not None and len(idx)]
    return Batch.concat(parts)


# ---------------------------------------------------------------------------------------------
# Mined runs.


def load_mined(run: str | Path, pool: str | Path | None = None) -> tuple[Store, np.ndarray]:
    """The pool and the sample ids of a mined (or random) run directory.

    Parameters
    ----------
    run : a finished run directory (``mined.parquet`` and ``run.json``), opened and checked by
        :meth:`simdex.cascade.run.Run.open`
    pool : the pool directory; default ``run.json``'s ``inputs.pool.path``

    Returns
    -------
    pool : Store
    samples : int64 array of shape (n,), sorted distinct sample ids; rows naming no sample of
        the pool are logged and skipped
    """
    from simdex.cascade.run import Run
    from simdex.store import store_checksum

    run = Path(run)
    table_path = run / "mined.parquet"
    opened = Run.open(run)  # checked as every reader checks a run: sizes, sha256, record
    if pool is None:
        pool = _pool_from_run(run, opened.info)
    store = Store.open(pool)
    mined_from = (opened.info.get("inputs") or {}).get("pool", {}).get("sha256")
    if mined_from and mined_from != store_checksum(store):
        log.warning("%s: not the pool %s was mined from (its checksum differs: grown or rebuilt "
                    "since); the mined rows are read by episode and start frame", store.path, run)
    table = opened.mined.select(["episode", "start_frame"])
    ep = table.column("episode").to_numpy().astype(np.int64)
    frame = table.column("start_frame").to_numpy().astype(np.int64)
    ok = (ep >= 0) & (ep < store.n_episodes)
    n_samp = store.column("n_samples")
    ok[ok] &= (frame[ok] >= 0) & (frame[ok] < n_samp[ep[ok]])
    if not ok.all():
        log.warning("%s: %d of %d rows name no sample of %s; skipped", table_path,
                    int((~ok).sum()), len(ok), store.path)
    samples = np.unique(store.sample_id(ep[ok], frame[ok]).astype(np.int64))
    log.info("%s: %d mined samples from %s", run, len(samples), store.path)
    return store, samples


def _pool_from_run(run: Path, meta: dict) -> Path:
    """The pool a run's ``run.json`` (``meta``) names."""
    meta_path = run / "run.json"
    try:
        path = Path(meta["inputs"]["pool"]["path"])
    except (KeyError, TypeError) as e:
        raise InputError(str(meta_path), "has no inputs.pool.path; pass the pool explicitly") \
            from e
    if not path.is_absolute() and not path.exists() and (run / path).exists():
        path = run / path  # a run directory that names its pool relative to itself
    return path


# ---------------------------------------------------------------------------------------------
# Validation split of the robot training data (early stopping).


REFITS = ("always", "fallback", "never")
"""When :func:`simdex.train.train` trains the kept step again on every robot window after a
:func:`validation_split` (``TrainConfig.refit``): after either rule, after the fallback
("windows") only, or never."""
REFIT_FLAGS = {True: "fallback", False: "never"}
"""The rule each value of the earlier ``refit`` flag (after the fallback split, or not) reads as."""


@dataclass
class ValidationSplit:
    """Robot training samples split into a training and a validation part.

    Attributes
    ----------
    train : int64 array of shape (n_train,), sample ids trained on
    val : int64 array of shape (n_val,), sample ids held out for early stopping
    rule : "episodes" (whole episodes held out) or "windows" (the fallback: the last windows
        of every episode)
    reason : why the fallback was taken ("" for "episodes")
    """

    train: np.ndarray
    val: np.ndarray
    rule: str
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"rule": self.rule, "reason": self.reason, "train_samples": int(len(self.train)),
                "val_samples": int(len(self.val))}


def validation_split(store: Store, frac: float = 0.2) -> ValidationSplit:
    """Hold out part of a robot store's own training data (never any test data).

    The rule: ``k = floor(frac · n)`` of the store's ``n`` episodes go to validation, evenly
    spaced in episode order (episode ``int((i + 0.5) · n / k)`` for ``i < k``), so in a store
    written task by task they spread over the tasks, evenly only when ``k`` is a multiple of
    their number: 12 episodes of 3 tasks hold out 2, from the first and the last task. (On
    the co-training benchmark, a split by task, which at 2 and 4 episodes per task must take
    the fallback below, scored worse than this one: ``docs/benchmarks.md``.)

    When ``k`` is 0 (fewer than ``1 / frac`` episodes, e.g. a single demonstration) no whole
    episode can be spared, so the **fallback** holds out the last ``frac / 2`` (at least one)
    windows of every episode instead and drops the training windows whose chunks overlap them
    (the ``HORIZON`` windows before), so no validated frame is trained on (an episode too
    short to keep a training window that way trains whole, unvalidated). The fallback is
    logged as a warning and named in :attr:`ValidationSplit.rule`; :func:`simdex.train.train`
    then refits on every window (``TrainConfig.refit``).
    """
    if not 0.0 < frac < 1.0:
        raise SimdexError(f"validation fraction must be in (0, 1), not {frac}")
    ep_of = store.sample_episode                                            # (n_samples,)
    episodes = np.unique(ep_of)
    n = len(episodes)
    k = int(np.floor(frac * n))
    if k > 0:
        val_eps = episodes[[int((i + 0.5) * n / k) for i in range(k)]]
        is_val = np.isin(ep_of, val_eps)
        return ValidationSplit(np.flatnonzero(~is_val).astype(np.int64),
                               np.flatnonzero(is_val).astype(np.int64), "episodes")
    reason = (f"{n} episode{'s' if n != 1 else ''} (< {int(np.ceil(1 / frac))}), so no whole "
              f"episode can be held out; holding out the last {frac / 2:.0%} of each "
              "episode's windows instead")
    log.warning("%s: validation split: %s", store.path, reason)
    train, val = [], []
    start = store.sample_start
    for e in episodes.tolist():
        ids = np.flatnonzero(ep_of == e)
        ids = ids[np.argsort(start[ids], kind="stable")]
        k = max(1, int(round(frac / 2 * len(ids))))
        v = ids[-k:]
        keep = ids[:-k][start[ids[:-k]] + HORIZON <= start[v].min()]  # no shared frame
        if len(keep) == 0:  # too short to keep a training window: the episode trains
            train.append(ids)
            continue
        train.append(keep)
        val.append(v)

    def cat(parts: list[np.ndarray]) -> np.ndarray:
        return (np.sort(np.concatenate(parts)).astype(np.int64) if parts
                else np.zeros(0, np.int64))

    return ValidationSplit(cat(train), cat(val), "windows", reason)
