"""Idle windows: samples whose hands barely move (waiting, holding, hands at rest).

Robot demonstrations have long idle stretches, and idle human windows (an episode's first
second, hands at rest) look alike whatever the task: matched to each other they crowd out the
samples that teach a policy something (``docs/benchmarks.md``, "g1"). A window is idle when all
three of its motion energies (:func:`simdex.store.window_motion`, means over its 30 steps) are
below :data:`IDLE_THRESHOLDS`. By default ``mine`` skips idle anchors and never indexes idle
pool samples, so a moving anchor never gets an idle human window (``--keep-idle`` opts out).

The thresholds were chosen on the bundled real data (``simdex bench g1`` prints the shares):
1.5 cm/s of wrist and fingertip speed and 0.15 rad/s of wrist rotation mark 6.8 % of the G1
windows (the waits before and after the grasp) and 2.2 % of the EgoDex windows (episode starts
at rest) as idle; the G1 teleoperator's median wrist speed is 3.6 cm/s, a human's 13 cm/s.
"""

from __future__ import annotations

import numpy as np

IDLE_THRESHOLDS = (0.015, 0.15, 0.015)
"""Wrist speed (m/s), wrist rotation speed (rad/s), fingertip speed (m/s) below which, all
three, a window is idle."""


def is_idle(motion: np.ndarray, thresholds: tuple[float, float, float] = IDLE_THRESHOLDS
            ) -> np.ndarray:
    """Idle flags ``(k,)`` bool of windows with motion energies ``motion (k, 3)``."""
    m = np.asarray(motion)
    return np.all(m < np.asarray(thresholds, np.float32), axis=1)


def settle_frames(store) -> np.ndarray:
    """Per episode, the frame at which its hands have settled into the task, int64
    ``(n_episodes,)``: the first local minimum of the wrist speed (the faster valid hand,
    a 5-frame running mean) at or below the episode's median speed, in its first half; 0 for
    an episode that starts at or below its median speed and slowing, or is too short.

    Read from the data, not a fixed frame count: an EgoDex recording starts while the hands
    come into view and the tracker locks on (fast or jittering wrists); the first lull after
    that is where the task motion starts. Only the wrist deltas and validity bits are read.
    """
    from simdex.layout import delta_slice
    from simdex.store import LEFT, RIGHT

    ff, nf = store.column("first_frame"), store.column("n_frames")
    out = np.zeros(len(nf), np.int64)
    for e, (f0, n) in enumerate(zip(ff, nf, strict=True)):
        if n < 8:
            continue
        a = np.asarray(store.action[f0:f0 + n], np.float32)
        v = np.asarray(store.valid[f0:f0 + n])
        speed = np.zeros(n)
        for h, bit in enumerate((LEFT, RIGHT)):
            s = np.sqrt((a[:, delta_slice(h)][:, :3] ** 2).sum(axis=1))
            speed = np.maximum(speed, np.where((v & bit) > 0, s, 0.0))
        smooth = np.convolve(speed, np.ones(5) / 5, mode="same")
        med = np.median(smooth)
        t = np.arange(1, n // 2)
        lull = t[(smooth[t] <= med) & (smooth[t] <= smooth[t - 1]) & (smooth[t] <= smooth[t + 1])]
        out[e] = int(lull[0]) if len(lull) else 0
    return out


def episode_start(store) -> np.ndarray:
    """bool ``(n_samples,)``: windows that start before their episode's hands settle
    (:func:`settle_frames`)."""
    settle = settle_frames(store)
    ep = np.asarray(store.sample_episode)
    return store.sample_frame(np.arange(store.n_samples)) < settle[ep]
