"""Kinematics of synthetic episodes: skill keyframes → wrists, fingers, body and head.

Everything here is in the hip's gravity-aligned **body frame** (+Y up, +Z forward, +X the
subject's left) and vectorised over frames; :func:`simdex.synth.egodex.generate_episode` maps the
result to the world. Role coordinates, hand frames and the hand model are described in
:mod:`simdex.synth.skills`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from simdex.synth.skills import KNUCKLES, THUMB_KNUCKLE, Skill, grip_pose

SIDES = ("left", "right")
TIPS = ("ThumbTip", "IndexFingerTip", "MiddleFingerTip", "RingFingerTip", "LittleFingerTip")
KNUCKLE_JOINTS = ("IndexFingerKnuckle", "MiddleFingerKnuckle", "LittleFingerKnuckle",
                  "ThumbKnuckle")
FPS = 30
MIRROR = np.diag([-1.0, 1.0, 1.0])  # the body's sagittal plane (x is the subject's left)
FLIP_RIGHT = np.diag([-1.0, -1.0, 1.0])  # physical frame -> EgoDex right wrist frame

# Role-coordinate base positions (m, body frame of the hip) of [support, dominant], both written
# as right hands (x < 0); measured hand positions in the real files are x ±0.1–0.24,
# y 0.38–0.52 above the hip, z 0.35–0.44 in front of it.
BASE = np.array([(-0.16, 0.42, 0.36), (-0.17, 0.42, 0.38)])


@dataclass(frozen=True)
class EpisodeParams:
    """Per-episode variation (drawn by :func:`simdex.synth.egodex.generate_episode`)."""

    n: int
    speed: float
    amp: float
    scale: float
    left_handed: bool
    reverse: bool
    place: np.ndarray        # (3,) workspace offset, body frame
    spread: float            # extra lateral distance of the hands from the midline
    phase0: float
    sitting: bool


def smooth_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float,
                  frames: float) -> np.ndarray:
    """Low-pass Gaussian noise along axis 0 with standard deviation about ``sigma``."""
    white = rng.standard_normal(shape)
    if frames <= 0:
        return sigma * white
    gain = np.sqrt(2 * np.sqrt(np.pi) * frames)  # undo the filter's variance reduction
    return sigma * gain * gaussian_filter1d(white, frames, axis=0, mode="nearest")


def phase(rng: np.random.Generator, p: EpisodeParams, sk: Skill) -> np.ndarray:
    """Skill phase in [0, 1) per frame, with a gentle random time warp."""
    t = np.arange(p.n) / FPS
    cycle = sk.duration / p.speed
    warp = 0.04 * np.sin(2 * np.pi * t / cycle + rng.uniform(0, 2 * np.pi))
    phi = np.mod(t / cycle + p.phase0 + warp, 1.0)
    return 1.0 - phi if p.reverse else phi


def _keyframes(sk: Skill, phi: np.ndarray) -> np.ndarray:
    """Minimum-jerk interpolation of the skill's keyframes: (n, 2, 11) [support, dominant]."""
    phases, vals = sk.table()
    seg = np.clip(np.searchsorted(phases, phi, side="right") - 1, 0, len(phases) - 2)
    u = (phi - phases[seg]) / (phases[seg + 1] - phases[seg])
    w = u ** 3 * (10 - 15 * u + 6 * u ** 2)
    return vals[seg] + w[:, None, None] * (vals[seg + 1] - vals[seg])


def _frame(f: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Physical hand frame ``[f, n, f × n]`` (3, 3) from a finger direction and palm normal."""
    f = np.asarray(f, float) / np.linalg.norm(f)
    n = np.asarray(n, float) - f * (np.dot(n, f))
    n = n / np.linalg.norm(n)
    return np.stack([f, n, np.cross(f, n)], axis=1)


def hand_motion(rng: np.random.Generator, sk: Skill, p: EpisodeParams, phi: np.ndarray):
    """Wrist positions (n, 2, 3), EgoDex wrist rotations (n, 2, 3, 3) and closures (n, 2, 5)
    of the [left, right] hands in the body frame."""
    v = _keyframes(sk, phi)                                       # (n, 2, 11) [sup, dom]
    n = p.n
    o = BASE + p.amp * v[..., :3] + smooth_noise(rng, (n, 2, 3), 0.008, 20)
    o[..., 0] -= p.spread
    rv = p.amp * v[..., 3:6] + smooth_noise(rng, (n, 2, 3), 0.04, 15)
    P0 = np.stack([_frame(*sk.orient[1]), _frame(*sk.orient[0])])  # [sup, dom]
    P = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, 2, 3, 3) @ P0
    close = np.clip(v[..., 6:] + smooth_noise(rng, (n, 2, 5), 0.03, 10), 0.0, 1.0)
    # Roles to hands: the left hand is always the mirror image of a role written as a right hand.
    order = [1, 0] if p.left_handed else [0, 1]                    # role index of [left, right]
    o, P, close = o[:, order], P[:, order], close[:, order]
    o[:, 0] = o[:, 0] @ MIRROR
    P[:, 0] = MIRROR @ P[:, 0] @ np.diag([1.0, 1.0, -1.0])
    o = o + p.place
    R = P.copy()
    R[:, 1] = P[:, 1] @ FLIP_RIGHT
    grips = [sk.grips[i] for i in ([0, 1] if not p.left_handed else [1, 0])]
    return o, R, close, grips  # grips of [left, right]


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1, -s, c
    return R


def body(rng: np.random.Generator, p: EpisodeParams) -> tuple[np.ndarray, np.ndarray]:
    """Gravity-aligned body frames and hip poses, both (n, 4, 4) body/hip-to-world."""
    n = p.n
    yaw = rng.uniform(-np.pi, np.pi) + smooth_noise(rng, (n,), 0.05, 45)
    B = np.zeros((n, 4, 4))
    B[:, :3, :3] = _rot_y(yaw)
    height = rng.uniform(0.40, 0.50) if p.sitting else rng.uniform(0.88, 0.98)
    B[:, :3, 3] = (np.array([rng.uniform(-2, 2), height, rng.uniform(-2, 2)])
                   + smooth_noise(rng, (n, 3), 0.008, 30))
    B[:, 3, 3] = 1
    pitch, roll = rng.uniform(-0.25, 0.12), rng.uniform(-0.03, 0.03)  # hip tilt, as measured
    tilt = Rotation.from_euler("xz", [pitch, roll]).as_matrix()
    hip = B.copy()
    hip[:, :3, :3] = B[:, :3, :3] @ tilt
    return B, hip


def _look(yaw: np.ndarray, down: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera axes (n, 3, 3), OpenCV (x right, y down, z forward), from yaw, pitch down, roll."""
    z = np.stack([np.cos(down) * np.sin(yaw), -np.sin(down), np.cos(down) * np.cos(yaw)], 1)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    r = roll[:, None]
    return np.stack([np.cos(r) * x + np.sin(r) * y, np.cos(r) * y - np.sin(r) * x, z], axis=2)


def camera(rng: np.random.Generator, p: EpisodeParams, wrist: np.ndarray) -> np.ndarray:
    """Camera-to-body poses (n, 4, 4), OpenCV axes, the head turned partly toward the hands.

    ``wrist`` (n, 2, 3) are the wrist positions in the body frame.
    """
    n = p.n
    head = np.array([0.02, 0.70 if p.sitting else 0.67, 0.18]) + smooth_noise(rng, (n, 3),
                                                                              0.006, 20)
    hands = gaussian_filter1d(wrist, 8, axis=0, mode="nearest") - head[:, None]     # (n, 2, 3)
    d = hands.mean(axis=1)
    yaw = 0.7 * np.arctan2(d[:, 0], d[:, 2]) + smooth_noise(rng, (n,), 0.03, 25)
    # Pitch part of the way toward the hands, as in the real files (about 25 degrees down) ...
    down = 0.6 * np.arctan2(-d[:, 1], np.hypot(d[:, 0], d[:, 2])) + rng.normal(0, 0.04)
    roll = smooth_noise(rng, (n,), 0.02, 30)
    # ... but more where the lower hand would leave the image (y / z below 0.6 of 0.73).
    R = _look(yaw, down, roll)
    cam = np.einsum("nji,nkj->nki", R, hands)                                      # (n, 2, 3)
    ratio = (cam[..., 1] / np.maximum(cam[..., 2], 0.05)).max(axis=1)
    extra = np.maximum(np.arctan(ratio) - np.arctan(0.6), 0.0)
    R = _look(yaw, down + gaussian_filter1d(extra, 5, mode="nearest") * 1.2, roll)
    C = np.zeros((n, 4, 4))
    C[:, :3, :3], C[:, :3, 3], C[:, 3, 3] = R, head, 1
    return C


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1
    return R


def dropouts(rng: np.random.Generator, n: int, lost_hand: float, dropout: float) -> np.ndarray:
    """Per hand, frames (2, n) bool where tracking is lost: the whole episode with probability
    ``lost_hand``, else one segment of 6–45 frames with probability ``dropout``."""
    lost = np.zeros((2, n), dtype=bool)
    for hnd in range(2):
        if rng.random() < lost_hand:
            lost[hnd] = True
        elif rng.random() < dropout:
            length = int(rng.integers(6, 46))
            a = int(rng.integers(0, max(1, n - length)))
            lost[hnd, a:a + length] = True
    return lost


def freeze(o: np.ndarray, R: np.ndarray, lost: np.ndarray, rng: np.random.Generator) -> None:
    """In lost frames a hand holds its pose from the segment start and drifts (in place)."""
    for hnd in range(2):
        if not lost[hnd].any():
            continue
        idx = np.arange(len(o))
        start = np.maximum.accumulate(np.where(~lost[hnd] | np.r_[True, ~lost[hnd][:-1]], idx, 0))
        drift = np.cumsum(rng.normal(0, 0.002, (len(o), 3)), axis=0)
        drift -= drift[start]
        m = lost[hnd]
        o[m, hnd] = o[start[m], hnd] + drift[m]
        R[m, hnd] = R[start[m], hnd]


def joints(o: np.ndarray, R: np.ndarray, close: np.ndarray, grips: list[str], scale: float,
           rng: np.random.Generator, noise: float) -> tuple[list[str], np.ndarray]:
    """Joint-to-body poses of both hands (wrist, fingertips, knuckles) with tracking noise.

    Returns
    -------
    names : list of the 2 x 10 joint names
    poses : float64 array of shape (n, 20, 4, 4)
    """
    n = len(o)
    rv = smooth_noise(rng, (n, 2, 3), 0.012 * noise, 3)
    Rw = R @ Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, 2, 3, 3)
    ow = o + smooth_noise(rng, (n, 2, 3), 0.0015 * noise, 3) + rng.normal(0, 0.0007 * noise,
                                                                          (n, 2, 3))
    tip_noise = smooth_noise(rng, (n, 2, 5, 3), 0.002 * noise, 2) + rng.normal(
        0, 0.0015 * noise, (n, 2, 5, 3))
    knuckles = np.concatenate([KNUCKLES[[0, 1, 3]], THUMB_KNUCKLE[None]]) * scale   # (4, 3)
    names: list[str] = []
    poses = np.zeros((n, 20, 4, 4))
    for hnd, side in enumerate(SIDES):
        tips, flex = grip_pose(grips[hnd], close[:, hnd], scale)
        loc = np.concatenate([np.zeros((n, 1, 3)), tips + tip_noise[:, hnd],
                              np.broadcast_to(knuckles, (n, 4, 3))], axis=1)       # (n, 10, 3)
        ang = np.concatenate([np.zeros((n, 1)), flex, np.zeros((n, 4))], axis=1)   # (n, 10)
        if side == "right":
            loc = -loc  # right-hand wrist-local coordinates are the left's negated
        sl = slice(10 * hnd, 10 * hnd + 10)
        poses[:, sl, :3, :3] = Rw[:, hnd, None] @ _rot_z(ang)
        poses[:, sl, :3, 3] = ow[:, hnd, None] + np.einsum("nij,nkj->nki", Rw[:, hnd], loc)
        names += [f"{side}{j}" for j in ("Hand",) + TIPS + KNUCKLE_JOINTS]
    poses[..., 3, 3] = 1
    return names, poses
