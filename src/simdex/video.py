"""Reading frames from episode videos: EgoDex MP4 (1920x1080; H.264 or MPEG-4 Part 2 in the
bundled sample) and LeRobot AV1 (the Unitree G1 head camera, 640x480).

OpenCV's FFmpeg backend decodes all three. AV1 needs an OpenCV wheel that bundles libdav1d:
``opencv-python-headless`` 5.1 does (checked on the G1 videos); the Linux wheels up to 4.11 do
not (they open the file and then decode no frame, reported here as an ``InputError`` that names
the codec), so no other video library is needed with a recent wheel.

Seeking with ``CAP_PROP_POS_FRAMES`` was checked to be frame-accurate on all three codecs; it is
used when the clip starts far enough into the video, otherwise frames are read sequentially.

Frames come back as uint8 arrays, grey by default, resized with ``INTER_AREA`` (the right filter
for shrinking: it averages, so fine texture does not alias into false motion). Code that needs
many windows of one episode should decode it once with :func:`read_frames` and slice the array.
"""

from __future__ import annotations

import logging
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


def _open(path: str | Path):
    import cv2

    if not Path(path).is_file():
        raise InputError(str(path), "video file does not exist")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise InputError(str(path), "cannot open video (unknown container or codec)")
    return cap


def _codec(cap) -> str:
    import cv2

    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
    name = fourcc.to_bytes(4, "little").decode("latin-1").strip("\0 ")
    hint = " (this OpenCV build may lack an AV1 decoder)" if name.lower() == "av01" else ""
    return f"codec {name or 'unknown'}{hint}"


def _info(cap, path: str | Path) -> VideoInfo:
    import cv2

    info = VideoInfo(
        n_frames=int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
        fps=float(cap.get(cv2.CAP_PROP_FPS)),
        width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
    )
    if info.width <= 0 or info.height <= 0:
        raise InputError(str(path), f"video reports no frame size ({info.width}x{info.height})")
    return info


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
    cap = _open(path)
    try:
        return _info(cap, path)
    finally:
        cap.release()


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
    img = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY if gray else cv2.COLOR_BGR2RGB)
    if (img.shape[1], img.shape[0]) != out:
        img = cv2.resize(img, out, interpolation=cv2.INTER_AREA)
    return img


def _read_n(cap, path: str | Path, first: int, count: int, out: tuple[int, int],
            gray: bool) -> list[np.ndarray]:
    frames = []
    for k in range(count):
        ok, frame = cap.read()
        if not ok:
            raise InputError(str(path), f"decoding stopped at frame {first + k} (wanted "
                             f"frames {first}-{first + count - 1}; {_codec(cap)})")
        frames.append(_convert(frame, out, gray))
    return frames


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
    import cv2

    if start < 0 or length < 0:
        raise InputError(str(path), f"bad clip start={start} length={length}")
    cap = _open(path)
    try:
        info = _info(cap, path)
        if start + length > info.n_frames:
            raise InputError(str(path), f"clip frames {start}-{start + length - 1} run past the "
                             f"end of the video ({info.n_frames} frames)")
        out = output_size(size, info.width, info.height)
        if start >= SEEK_MIN:
            cap.set(cv2.CAP_PROP_POS_FRAMES, start)
        else:
            for k in range(start):  # grab() decodes but skips the colour conversion
                if not cap.grab():
                    raise InputError(str(path), f"decoding stopped at frame {k}; {_codec(cap)}")
        return _stack(_read_n(cap, path, start, length, out, gray), out, gray)
    finally:
        cap.release()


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
    cap = _open(path)
    try:
        info = _info(cap, path)
        out = output_size(size, info.width, info.height)
        frames = []
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(_convert(frame, out, gray))
        if not frames:
            raise InputError(str(path), f"no frame decodes; {_codec(cap)}")
    finally:
        cap.release()
    if len(frames) != info.n_frames:
        log.warning("%s: decoded %d frames, container says %d", path, len(frames), info.n_frames)
    return _stack(frames, out, gray)
