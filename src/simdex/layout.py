"""The action layout: every dimension of the 42-D shared action and the 88-D training action.

This is the one place where dimensions are named (SiMDex §3.1, "Shared action"; §3.3). Other
modules import the slices below instead of writing index arithmetic of their own.

Per timestep ``a_t = (d_L, d_R, p_L, p_R)``:

- ``d_H`` (6-D, ``H`` in L, R): the wrist's local delta in the canonical wrist frame of ``t``:
  translation ``R_tᵀ(o_{t+1} − o_t)`` in metres, then the rotation vector of ``R_tᵀR_{t+1}`` in
  radians. The delta of the last frame of an episode is zero and not valid.
- ``p_H`` (15-D): the five fingertips (thumb, index, middle, ring, little) in the canonical wrist
  frame, ``q_loc = T_t⁻¹ q`` in metres, each as x, y, z.

The left hand is expressed in the mirror image of the right hand's convention (see
:mod:`simdex.representation`), so a left and a right hand doing the same thing give the same
numbers.

The 88-D training action appends 46 robot-specific dims (arm and hand joints in the robot's own
units); human samples leave them masked.
"""

from __future__ import annotations

import numpy as np

HORIZON = 30
"""Future steps per sample (the action chunk length H)."""
WINDOW = HORIZON + 1
"""Frames a sample spans: the current frame and a 30-step future (t … t+30)."""
FPS = 30
"""Frame rate of every store; other rates are resampled on import."""

HANDS = ("left", "right")
FINGERS = ("thumb", "index", "middle", "ring", "little")
AXES = ("x", "y", "z")

DELTA_DIM = 6
TIPS_DIM = 15
SHARED_DIM = 42
ROBOT_DIM = 46
ACTION_DIM = SHARED_DIM + ROBOT_DIM  # 88


def delta_slice(hand: int) -> slice:
    """Columns of ``d_H`` (hand 0 = left, 1 = right) in the 42/88-D action."""
    return slice(DELTA_DIM * hand, DELTA_DIM * (hand + 1))


def tips_slice(hand: int) -> slice:
    """Columns of ``p_H`` (hand 0 = left, 1 = right) in the 42/88-D action."""
    start = 2 * DELTA_DIM + TIPS_DIM * hand
    return slice(start, start + TIPS_DIM)


def finger_slice(hand: int, finger: int) -> slice:
    """Columns of one fingertip's x, y, z."""
    start = tips_slice(hand).start + 3 * finger
    return slice(start, start + 3)


def finger_columns(fingers) -> np.ndarray | None:
    """Per-hand fingertip columns ``(2, 15)`` float32 (1 kept, 0 dropped) of a finger set
    ``(2, 5)`` bool (a robot hand lacking fingers); None when every finger is there."""
    if fingers is None or np.all(fingers):
        return None
    return np.repeat(np.asarray(fingers, np.float32), 3, axis=1)


SHARED = slice(0, SHARED_DIM)
ROBOT = slice(SHARED_DIM, ACTION_DIM)


def _names() -> tuple[str, ...]:
    names: list[str] = []
    for hand in HANDS:
        names += [f"d_{hand}.trans_{a}" for a in AXES]
        names += [f"d_{hand}.rot_{a}" for a in AXES]
    for hand in HANDS:
        names += [f"p_{hand}.{f}_{a}" for f in FINGERS for a in AXES]
    names += [f"robot.{i:02d}" for i in range(ROBOT_DIM)]
    return tuple(names)


ACTION_NAMES: tuple[str, ...] = _names()
"""Name of each of the 88 dims; the first 42 are the shared action."""
SHARED_NAMES = ACTION_NAMES[:SHARED_DIM]

assert len(ACTION_NAMES) == ACTION_DIM
