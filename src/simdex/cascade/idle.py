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
