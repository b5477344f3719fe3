"""Reading frames from episode videos: EgoDex MP4 (1920x1080; H.264 or MPEG-4 Part 2 in the
bundled sample) and LeRobot AV1 (the Unitree G1 head camera, 640x480).

Decoding is PyAV's (FFmpeg, with libdav1d for AV1 in its wheels): the library LeRobot itself
decodes with, so simdex and ``lerobot`` share one environment. OpenCV's Linux wheels decode AV1
only from 5.1, a version every LeRobot release rules out; OpenCV stays for optical flow,
resizing and writing mp4v.

Seeking goes to the keyframe before the clip and decodes forward to its first frame, counted
from each frame's timestamp (frame-accurate on all three codecs); clips that start early are
read from the beginning.

Frames come back as uint8 arrays, grey by default, resized with ``INTER_AREA`` (the right filter
for shrinking: it averages, so fine texture does not alias into false motion). Code that needs
many windows of one episode should decode it once with :func:`read_frames` and slice the array.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from simdex.errors import InputError

log = logging.getLogger(__name__)

SEEK_MIN = 48
"""Clips starting at least this many frames in are reached by seeking, earlier ones by reading."""


class VideoInfo(NamedTuple):
    """What the container says about a video."""

    n_frames: int
    fps: float
    width: int
    height: int


Size = tuple[int, int] | int | None
"""Output size: ``(width, height)``, a width (height keeps the aspect ratio) or None (native)."""


class _Video:
    """An open video: the container, its first video stream and what it says about itself."""

    def __init__(self, path: str | Path):
        import av

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(str(path), "video file does not exist")
        try:
            self.container = av.open(str(path))
        except (av.FFmpegError, OSError, ValueError) as e:
            raise InputError(str(path), f"cannot open video ({type(e).__name__}: {e})") from None
        if not self.container.streams.video:
            self.container.close()
            raise InputError(str(path), "no video stream")
        self.stream = self.container.streams.video[0]
        self.stream.thread_type = "AUTO"
        self.codec = self.stream.codec_context.name or "unknown"

    def info(self) -> VideoInfo:
        s = self.stream
        rate = s.average_rate or s.guessed_rate or 0
        w, h = s.codec_context.width, s.codec_context.height
        if w <= 0 or h <= 0:
            raise InputError(str(self.path), f"video reports no frame size ({w}x{h})")
        n = int(s.frames or 0)
        if n <= 0:  # the container does not say: count the packets that carry a frame
            n = sum(1 for p in self.container.demux(s) if p.size)
            self.container.seek(0)
        return VideoInfo(n_frames=n, fps=float(rate), width=int(w), height=int(h))

    def frames(self, start: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        """(index, RGB frame) from frame ``start`` on."""
        import av

        s = self.stream
        rate = float(s.average_rate or s.guessed_rate or 30)
        t0 = s.start_time or 0
        if start >= SEEK_MIN and s.time_base:
            self.container.seek(int(t0 + start / rate / s.time_base), stream=s, backward=True)
            counted = False  # indices from timestamps
        else:
            counted = True
        k = 0
        try:
            for frame in self.container.decode(s):
                if counted or frame.pts is None:
                    i = k
                else:
                    i = int(round(float((frame.pts - t0) * s.time_base) * rate))
                k += 1
                if i < start:
                    continue
                yield i, frame.to_ndarray(format="rgb24")
        except av.FFmpegError as e:
            raise InputError(str(self.path), f"decoding failed after frame {k} ({self.codec}: "
                             f"{e})") from None

    def close(self) -> None:
        self.container.close()


def video_info(path: str | Path) -> VideoInfo:
    """Frame count, frame rate and frame size of a video, from its container.

    Parameters
    ----------
    path : str or Path
        The video file.

    Returns
    -------
    VideoInfo
        ``(n_frames, fps, width, height)``; a named tuple.

    Raises
    ------
    InputError
        The file is missing or cannot be opened.
    """
    v = _Video(path)
    try:
        return v.info()
    finally:
        v.close()


def output_size(size: Size, width: int, height: int) -> tuple[int, int]:
    """The ``(width, height)`` frames of a ``width x height`` video are resized to.

    Parameters
    ----------
    size : (int, int), int or None
        ``(W, H)``; or a width W, the height following the aspect ratio (rounded, at least 1);
        or None for the native size.
    width, height : int
        The video's native frame size.
    """
    if size is None:
        return width, height
    if isinstance(size, int | np.integer):
        w = int(size)
        return w, max(1, round(height * w / width))
    w, h = (int(v) for v in size)
    return w, h


def _convert(frame: np.ndarray, out: tuple[int, int], gray: bool) -> np.ndarray:
    import cv2

    # Grey before resizing: a third of the pixels to filter.
    img = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if gray else frame
    if (img.shape[1], img.shape[0]) != out:
        img = cv2.resize(img, out, interpolation=cv2.INTER_AREA)
    return img


def _stack(frames: list[np.ndarray], out: tuple[int, int], gray: bool) -> np.ndarray:
    shape = (0, out[1], out[0]) if gray else (0, out[1], out[0], 3)
    return np.stack(frames) if frames else np.zeros(shape, np.uint8)


def read_clip(path: str | Path, start: int, length: int, size: Size = None,
              gray: bool = True) -> np.ndarray:
    """Frames ``start … start+length−1`` of a video.

    Parameters
    ----------
    path : str or Path
        The video file.
    start, length : int
        First frame (0-based) and number of frames.
    size : (int, int), int or None
        Output size, see :func:`output_size`.
    gray : bool
        Grey frames (default) or RGB.

    Returns
    -------
    uint8 array of shape (length, H, W), or (length, H, W, 3) when ``gray`` is False.

    Raises
    ------
    InputError
        The file is missing or undecodable, or the clip runs past the end of the video.
    """
    if start < 0 or length < 0:
        raise InputError(str(path), f"bad clip start={start} length={length}")
    v = _Video(path)
    try:
        info = v.info()
        if start + length > info.n_frames:
            raise InputError(str(path), f"clip frames {start}-{start + length - 1} run past the "
                             f"end of the video ({info.n_frames} frames)")
        out = output_size(size, info.width, info.height)
        frames = []
        if length:
            for i, rgb in v.frames(start):
                if i != start + len(frames):
                    raise InputError(str(path), f"frame {start + len(frames)} missing (got "
                                     f"{i}; {v.codec})")
                frames.append(_convert(rgb, out, gray))
                if len(frames) == length:
                    break
        if len(frames) < length:
            raise InputError(str(path), f"decoding stopped at frame {start + len(frames)} "
                             f"(wanted frames {start}-{start + length - 1}; codec {v.codec})")
        return _stack(frames, out, gray)
    finally:
        v.close()


def read_frames(path: str | Path, size: Size = None, gray: bool = True) -> np.ndarray:
    """Every frame of a video, decoded once.

    Parameters
    ----------
    path : str or Path
        The video file.
    size : (int, int), int or None
        Output size, see :func:`output_size`.
    gray : bool
        Grey frames (default) or RGB.

    Returns
    -------
    uint8 array of shape (n, H, W), or (n, H, W, 3) when ``gray`` is False; ``n`` is the number
    of frames actually decoded (logged when it differs from the container's count).

    Raises
    ------
    InputError
        The file is missing, cannot be opened, or no frame decodes.
    """
    v = _Video(path)
    try:
        info = v.info()
        out = output_size(size, info.width, info.height)
        frames = [_convert(rgb, out, gray) for _, rgb in v.frames(0)]
        if not frames:
            raise InputError(str(path), f"no frame decodes (codec {v.codec})")
    finally:
        v.close()
    if len(frames) != info.n_frames:
        log.warning("%s: decoded %d frames, container says %d", path, len(frames), info.n_frames)
    return _stack(frames, out, gray)
