"""Figures of the run report (:mod:`simdex.report.page`): matplotlib (Agg) PNGs, video strips.

Every function returns PNG bytes; :mod:`simdex.report.page` writes them. PNGs carry no timestamp or
version metadata, so the same run gives the same bytes.

Motion of one window (31 frames), as drawn:

- wrist paths: each hand's positions in the canonical wrist frame of the window's *first* frame,
  ``R_0ᵀ(o_t − o_0)``, in cm (the left hand is mirrored like every left hand in simdex, so a left
  and a right hand doing the same thing draw the same path);
- fingertip paths: the five fingertips in the wrist frame of each frame (the shared action's
  ``p_H``), in cm;
- speeds: translation ``|Δo|·30`` (m/s) and rotation ``|rotvec|·30`` (rad/s) of the per-step wrist
  deltas ``d_H``.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import NamedTuple

import numpy as np

from simdex.errors import InputError
from simdex.layout import FINGERS, FPS, HANDS, WINDOW, delta_slice, tips_slice
from simdex.store import LEFT, RIGHT, Store

log = logging.getLogger(__name__)

HAND_COLORS = {"left": "#1f77b4", "right": "#d62728"}
FINGER_COLORS = ("#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00")
STRIP_FRAMES = (0, 10, 20, 30)
"""Frames of a window shown in a video strip (offsets from its first frame)."""
STRIP_HEIGHT = 150


class Motion(NamedTuple):
    """What is drawn of one window; NaN where a hand or fingertip is not valid.

    wrist : float64 (31, 2, 3)        positions in the start wrist frame (m)
    tips : float64 (31, 2, 5, 3)      fingertips in the wrist frame (m)
    trans_speed, rot_speed : float64 (30, 2)   m/s, rad/s
    """

    wrist: np.ndarray
    tips: np.ndarray
    trans_speed: np.ndarray
    rot_speed: np.ndarray


class Panel(NamedTuple):
    """One column of a comparison figure: a title and the window's motion."""

    title: str
    motion: Motion


def window_motion(store: Store, sample: int) -> Motion:
    """The :class:`Motion` of sample ``sample`` of ``store``."""
    frames = int(store.sample_start[sample]) + np.arange(WINDOW)
    action = np.asarray(store.action[frames], dtype=np.float64)     # (31, 42)
    mask = store.shared_mask(frames)                                # (31, 42) bool
    action[~mask] = np.nan
    pose = store.wrist_pose(frames).astype(np.float64)              # (31, 2, 3, 4)
    valid = np.asarray(store.valid[frames])
    wrist = np.full((WINDOW, 2, 3), np.nan)
    tips = np.full((WINDOW, 2, 5, 3), np.nan)
    trans = np.full((WINDOW - 1, 2), np.nan)
    rot = np.full((WINDOW - 1, 2), np.nan)
    for h, bit in enumerate((LEFT, RIGHT)):
        ok = (valid & bit) > 0
        if not ok.any():
            continue
        R0, o0 = pose[0, h, :, :3], pose[0, h, :, 3]
        rel = (pose[:, h, :, 3] - o0) @ R0                          # R0ᵀ(o_t − o0), (31, 3)
        wrist[ok, h] = rel[ok]
        tips[:, h] = action[:, tips_slice(h)].reshape(WINDOW, 5, 3)
        d = action[:-1, delta_slice(h)]                              # (30, 6)
        trans[:, h] = np.linalg.norm(d[:, :3], axis=1) * FPS
        rot[:, h] = np.linalg.norm(d[:, 3:], axis=1) * FPS
    return Motion(wrist, tips, trans, rot)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _figure(width: float, height: float, layout: str | None = "constrained"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10})
    return plt.figure(figsize=(width, height), dpi=90, layout=layout)


def _limits(points: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Common centre and half-width (cubic box) of point clouds (…, 3), ignoring NaN."""
    pts = np.concatenate([p.reshape(-1, 3) for p in points])
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        return np.zeros(3), 1.0
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (lo + hi) / 2, max(float((hi - lo).max()) / 2 * 1.1, 0.5)


def _axes3d(ax, centre: np.ndarray, half: float) -> None:
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (cm)", labelpad=-4)
    ax.set_ylabel("y (cm)", labelpad=-4)
    ax.set_zlabel("z (cm)", labelpad=-4)
    ax.tick_params(labelsize=7, pad=0)
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.view_init(elev=20, azim=-60)


def _path(ax, xyz: np.ndarray, color: str, label: str | None) -> None:
    """A 3D path (n, 3) in cm with a dot at its start."""
    if not np.isfinite(xyz).any():
        return
    ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color=color, lw=1.6, label=label)
    ok = np.flatnonzero(np.isfinite(xyz).all(axis=1))
    if len(ok):
        s = xyz[ok[0]]
        ax.scatter([s[0]], [s[1]], [s[2]], color=color, s=14)


def _row_3d(fig, grid, row: int, panels: list[Panel], get, title: str) -> None:
    """One row of 3D path plots; ``get(motion)`` → list of (xyz (31, 3) in m, colour, label)."""
    series = [[(xyz * 100, c, lab) for xyz, c, lab in get(p.motion)] for p in panels]
    centre, half = _limits([s[0] for col in series for s in col] or [np.zeros((1, 3))])
    for j, (panel, col) in enumerate(zip(panels, series, strict=True)):
        ax = fig.add_subplot(grid[row, j], projection="3d")
        for xyz, c, lab in col:
            _path(ax, xyz, c, lab if j == 0 else None)
        _axes3d(ax, centre, half)
        ax.set_title(f"{panel.title}\n{title}" if row == 0 else title)
        if j == 0 and ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=7, frameon=False)


def _wrists(m: Motion) -> list:
    return [(m.wrist[:, h], HAND_COLORS[hand], f"{hand} wrist") for h, hand in enumerate(HANDS)]


def _tips(h: int):
    def get(m: Motion) -> list:
        return [(m.tips[:, h, k], FINGER_COLORS[k], f) for k, f in enumerate(FINGERS)]

    return get


def _row_speed(fig, grid, row: int, panels: list[Panel], field: str, unit: str) -> None:
    """Speed waveforms per hand; the anchor (first panel) is repeated in grey for reference."""
    t = np.arange(WINDOW - 1) / FPS
    top = max([np.nanmax(getattr(p.motion, field), initial=0.0) for p in panels]
              + [1e-3]) * 1.1
    ref = getattr(panels[0].motion, field)
    for j, panel in enumerate(panels):
        ax = fig.add_subplot(grid[row, j])
        y = getattr(panel.motion, field)
        for h in range(2 if j > 0 else 0):
            if np.isfinite(ref[:, h]).any():
                ax.plot(t, ref[:, h], color="0.7", lw=1.0, ls="--" if h == 0 else "-",
                        label="anchor (L dashed)" if h == 1 else None)
        for h, hand in enumerate(HANDS):
            if np.isfinite(y[:, h]).any():
                ax.plot(t, y[:, h], color=HAND_COLORS[hand], lw=1.5, label=hand)
        ax.set_ylim(0, top)
        ax.set_xlim(0, t[-1])
        ax.set_xlabel("time (s)")
        ax.set_title(f"{field.replace('_', ' ')} ({unit})")
        ax.grid(alpha=0.3)
        if j <= 1:
            ax.legend(fontsize=7, frameon=False, loc="best")


def motion_figure(panels: list[Panel]) -> bytes:
    """Anchor beside candidates: wrist paths, both hands' fingertip paths, both speeds.

    Parameters
    ----------
    panels : list of Panel
        The anchor first, then one candidate per stage (1-4 panels).

    Returns
    -------
    bytes
        A PNG, about 300 px wide per panel and 1200 px high.
    """
    n = len(panels)
    # fixed margins: a constrained layout of 3D axes costs as much as drawing them
    fig = _figure(max(3.4 * n, 6.0), 13.5, layout=None)
    grid = fig.add_gridspec(5, n, height_ratios=(1.25, 1.1, 1.1, 0.6, 0.6), left=0.04,
                            right=0.97, top=0.955, bottom=0.04, hspace=0.42, wspace=0.22)
    _row_3d(fig, grid, 0, panels, _wrists, "wrist paths, start wrist frame")
    _row_3d(fig, grid, 1, panels, _tips(1), "right fingertips, wrist frame")
    _row_3d(fig, grid, 2, panels, _tips(0), "left fingertips, wrist frame (mirrored)")
    _row_speed(fig, grid, 3, panels, "trans_speed", "m/s")
    _row_speed(fig, grid, 4, panels, "rot_speed", "rad/s")
    return _png(fig)


def video_strip(path: Path, start: int, offsets: tuple[int, ...] = STRIP_FRAMES,
                height: int = STRIP_HEIGHT) -> bytes:
    """Frames ``start + offsets`` of a video side by side, as PNG bytes.

    Parameters
    ----------
    path : Path
        The video file.
    start : int
        The window's first frame in the video.
    offsets : tuple of int
        Frames shown, relative to ``start`` (default 0, 10, 20, 30).
    height : int
        Height of each frame in pixels; the width keeps the aspect ratio.

    Raises
    ------
    InputError
        The video is missing, undecodable or too short.
    """
    import cv2

    from simdex.video import read_clip, video_info

    info = video_info(path)
    width = max(1, round(info.width * height / info.height))
    clip = read_clip(path, start, max(offsets) + 1, size=(width, height), gray=False)
    gap = np.full((height, 4, 3), 255, np.uint8)
    parts: list[np.ndarray] = []
    for k in offsets:
        parts += [clip[k], gap]
    rgb = np.concatenate(parts[:-1], axis=1)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(str(path), "cannot encode frames as PNG")
    return buf.tobytes()


def bar_figure(labels: list[str], series: dict[str, list[float]], title: str,
               xlabel: str) -> bytes:
    """Horizontal grouped bars: one group per label, one bar per series."""
    fig = _figure(7.5, max(2.2, 0.45 * len(labels) * max(1, len(series)) ** 0.5 + 1.2))
    ax = fig.add_subplot()
    k = max(1, len(series))
    h = 0.8 / k
    y = np.arange(len(labels))
    for i, (name, vals) in enumerate(series.items()):
        bars = ax.barh(y + (i - (k - 1) / 2) * h, vals, height=h, label=name)
        ax.bar_label(bars, fontsize=7, padding=2)
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    ax.grid(axis="x", alpha=0.3)
    if k > 1:
        ax.legend(fontsize=8, frameon=False)
    return _png(fig)


def hist_figure(values: np.ndarray, title: str, xlabel: str, integer: bool = False) -> bytes:
    """A histogram of ``values`` (n,), integer bins when ``integer``."""
    fig = _figure(6.0, 3.2)
    ax = fig.add_subplot()
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if integer and len(v):
        hi = int(v.max())
        bins = np.arange(0.5, hi + 1.5) if hi <= 40 else 40
    else:
        bins = 40
    ax.hist(v, bins=bins, color="#4c72b0", edgecolor="white")
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count")
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def score_figure(scores: dict[str, np.ndarray], notes: dict[str, str]) -> bytes:
    """One histogram per stage of the kept candidates' scores (stage → float64 (n,))."""
    n = max(1, len(scores))
    fig = _figure(4.0 * n, 3.3)
    for j, (stage, v) in enumerate(scores.items()):
        ax = fig.add_subplot(1, n, j + 1)
        v = v[np.isfinite(v)]
        ax.hist(v, bins=40, color="#55a868", edgecolor="white")
        ax.set_title(f"{stage} ({len(v):,} scores)")
        ax.set_xlabel(notes.get(stage, "score"))
        ax.set_ylabel("candidates")
        ax.grid(axis="y", alpha=0.3)
    return _png(fig)
