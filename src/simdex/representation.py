"""The morphology-agnostic representation (SiMDex §3.1): canonical wrist frames, shared action.

Both sources (EgoDex humans, robots through forward kinematics) end in :func:`retarget`: one
function, two sources. Each source gives per-frame wrist poses in its *native* wrist frames and
fingertip positions, all in one body-centred frame; :func:`retarget` moves the wrists onto the
**canonical wrist frame** and computes the 42-D shared action laid out in :mod:`simdex.layout`.

Canonical wrist frame (defined from hand geometry, :func:`canonical_axes`):

- origin at the wrist;
- ``x`` toward the middle-finger base (knuckle);
- ``z`` toward the index side: the index-minus-little knuckle direction, made orthogonal to ``x``;
- ``y`` the palm normal, pointing out of the palm (the side the fingers curl toward).

For the right hand ``(x, y, z)`` is a right-handed frame. The left hand is mirrored into the
right hand's convention: the same rule gives a *left*-handed frame (``det = −1``). Expressing a
left hand in that improper frame gives exactly the numbers its mirror image, a right hand, would
give (a reflection of the world cancels in ``Cᵀ(q − o)``), and ``R_tᵀR_{t+1}`` of two improper
frames is a proper rotation, so rotation vectors stay well defined. Each source's native wrist
frame maps onto the canonical one by one fixed matrix per hand (``C = R_native @ M``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from simdex.layout import DELTA_DIM, SHARED_DIM, TIPS_DIM, delta_slice, tips_slice

# ---------------------------------------------------------------------------------------------
# SE(3) helpers. Poses are (..., 4, 4) float arrays, joint-to-frame.


def se3(R: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Stack rotations ``(..., 3, 3)`` and translations ``(..., 3)`` into poses ``(..., 4, 4)``."""
    T = np.zeros(R.shape[:-2] + (4, 4), dtype=np.result_type(R, o))
    T[..., :3, :3] = R
    T[..., :3, 3] = o
    T[..., 3, 3] = 1
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid (or mirrored-rigid) poses ``(..., 4, 4)``: ``[Rᵀ | −Rᵀo]``."""
    R = T[..., :3, :3]
    o = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return se3(Rt, -np.einsum("...ij,...j->...i", Rt, o))


def transform_points(T: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Apply poses ``(..., 4, 4)`` to points ``(..., k, 3)`` (one pose per leading index)."""
    return np.einsum("...ij,...kj->...ki", T[..., :3, :3], q) + T[..., None, :3, 3]


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` (x, y, z, w; w ≥ 0) of proper rotations ``(..., 3, 3)``.

    Shepperd's method, vectorised: each matrix uses the largest of the four candidate
    denominators, so it is exact to rounding without the SVD scipy's ``from_matrix`` runs.
    """
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1)
    k = cand.argmax(axis=1)
    q = np.empty((len(m), 4))
    for c in range(4):
        sel = k == c
        if not sel.any():
            continue
        r = m[sel]
        if c == 3:
            w = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / w, (r[:, 0, 2] - r[:, 2, 0]) / w,
                               (r[:, 1, 0] - r[:, 0, 1]) / w, 0.25 * w], axis=1)
        else:
            i, j, l = c, (c + 1) % 3, (c + 2) % 3
            s = np.sqrt(1.0 + r[:, i, i] - r[:, j, j] - r[:, l, l]) * 2
            v = np.empty((len(r), 4))
            v[:, i] = 0.25 * s
            v[:, j] = (r[:, j, i] + r[:, i, j]) / s
            v[:, l] = (r[:, l, i] + r[:, i, l]) / s
            v[:, 3] = (r[:, l, j] - r[:, j, l]) / s
            q[sel] = v
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))


def rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (radians, angle in [0, π]) of proper rotations."""
    q = quat_from_matrix(R)
    v = q[..., :3]
    sin = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(sin, q[..., 3:])
    # angle / sin(angle / 2), with its limit 2 at zero
    scale = np.where(sin > 1e-12, angle / np.maximum(sin, 1e-300), 2.0)
    return v * scale


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)``."""
    shape = v.shape[:-1]
    flat = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(shape + (3, 3))


def orthonormality_error(R: np.ndarray) -> np.ndarray:
    """Per-matrix ``max |RᵀR − I|`` of ``(..., 3, 3)``; large values mean a broken rotation."""
    RtR = np.einsum("...ji,...jk->...ik", R, R)
    return np.abs(RtR - np.eye(3)).max(axis=(-1, -2))


# ---------------------------------------------------------------------------------------------
# Canonical wrist frame.


def canonical_axes(
    middle_knuckle: np.ndarray,
    index_knuckle: np.ndarray,
    little_knuckle: np.ndarray,
    side: str,
) -> np.ndarray:
    """Fixed matrix ``M`` (3, 3) mapping a native wrist frame onto the canonical one.

    Parameters
    ----------
    middle_knuckle, index_knuckle, little_knuckle : arrays of shape (3,)
        The knuckles (finger bases) in the *native* wrist frame, e.g. averaged over confident
        frames or read off a robot model's rest pose.
    side : "left" or "right"

    Returns
    -------
    M : float64 array of shape (3, 3)
        Columns are the canonical axes in native coordinates, so ``R_canonical = R_native @ M``.
        ``det(M) = +1`` for the right hand and ``−1`` for the left (the mirror).
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")
    x = np.asarray(middle_knuckle, dtype=np.float64)
    x = x / np.linalg.norm(x)
    z = np.asarray(index_knuckle, dtype=np.float64) - np.asarray(little_knuckle, dtype=np.float64)
    z = z - x * (z @ x)
    z = z / np.linalg.norm(z)
    y = np.cross(z, x) if side == "right" else np.cross(x, z)
    return np.stack([x, y, z], axis=1)


def axes_from_directions(forward: np.ndarray, palm_normal: np.ndarray, side: str) -> np.ndarray:
    """Fixed matrix ``M`` (3, 3) from a hand's forward and palm-normal directions.

    For hands whose knuckles cannot define the frame (a parallel-jaw gripper): ``x`` is
    ``forward``, ``y`` is ``palm_normal`` made orthogonal to it, and ``z`` completes the frame
    as in :func:`canonical_axes` (right-handed for the right hand, mirrored for the left).

    Parameters
    ----------
    forward, palm_normal : arrays of shape (3,) in the native wrist frame
    side : "left" or "right"

    Returns
    -------
    M : float64 array of shape (3, 3), columns the canonical axes in native coordinates.
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")
    x = np.asarray(forward, dtype=np.float64)
    x = x / np.linalg.norm(x)
    y = np.asarray(palm_normal, dtype=np.float64)
    y = y - x * (y @ x)
    y = y / np.linalg.norm(y)
    z = np.cross(x, y) if side == "right" else np.cross(y, x)
    return np.stack([x, y, z], axis=1)


# ---------------------------------------------------------------------------------------------
# Shared action.


def hand_action(R: np.ndarray, o: np.ndarray, tips: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wrist local deltas and wrist-local fingertips of one hand.

    Parameters
    ----------
    R : array of shape (n, 3, 3)
        Canonical wrist frames (improper for the left hand).
    o : array of shape (n, 3)
        Wrist positions.
    tips : array of shape (n, 5, 3)
        Fingertip positions (thumb, index, middle, ring, little), same frame as ``o``.

    Returns
    -------
    d : float64 array of shape (n, 6)
        ``R_tᵀ(o_{t+1} − o_t)`` then rotvec(``R_tᵀR_{t+1}``); the last row is zero.
    p : float64 array of shape (n, 15)
        ``R_tᵀ(q − o_t)`` for the five fingertips.
    """
    n = len(R)
    R = np.asarray(R, dtype=np.float64)
    o = np.asarray(o, dtype=np.float64)
    Rt = np.swapaxes(R, -1, -2)
    p = np.einsum("nij,nkj->nki", Rt, np.asarray(tips, dtype=np.float64) - o[:, None, :])
    d = np.zeros((n, DELTA_DIM))
    if n > 1:
        d[:-1, :3] = np.einsum("nij,nj->ni", Rt[:-1], o[1:] - o[:-1])
        d[:-1, 3:] = rotvec(Rt[:-1] @ R[1:])
    return d, p.reshape(n, TIPS_DIM)


@dataclass(frozen=True)
class Retargeted:
    """Output of :func:`retarget` for one episode of ``n`` frames.

    Attributes
    ----------
    action : float32 array of shape (n, 42)
        The shared action per frame (layout in :mod:`simdex.layout`).
    wrist : float32 array of shape (n, 2, 3, 4)
        Canonical wrist pose ``[R | o]`` per hand (left, right) in the source's body frame.
    """

    action: np.ndarray
    wrist: np.ndarray


def retarget(wrist_native: np.ndarray, tips: np.ndarray, axes: np.ndarray) -> Retargeted:
    """Shared action of an episode: the single code path for every source.

    Parameters
    ----------
    wrist_native : array of shape (n, 2, 4, 4)
        Wrist poses (left, right) in the source's native wrist frames, body-centred.
    tips : array of shape (n, 2, 5, 3)
        Fingertips (thumb … little) per hand, same frame.
    axes : array of shape (2, 3, 3)
        Per hand the fixed native-to-canonical matrix from :func:`canonical_axes`.

    Returns
    -------
    Retargeted
    """
    n = wrist_native.shape[0]
    action = np.zeros((n, SHARED_DIM), dtype=np.float64)
    wrist = np.zeros((n, 2, 3, 4), dtype=np.float32)
    for h in range(2):
        R = np.asarray(wrist_native[:, h, :3, :3], dtype=np.float64) @ axes[h]
        o = np.asarray(wrist_native[:, h, :3, 3], dtype=np.float64)
        d, p = hand_action(R, o, tips[:, h])
        action[:, delta_slice(h)] = d
        action[:, tips_slice(h)] = p
        wrist[:, h, :, :3] = R
        wrist[:, h, :, 3] = o
    return Retargeted(action=action.astype(np.float32), wrist=wrist)


def integrate_deltas(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integrate wrist local deltas back into a trajectory in the start frame.

    Parameters
    ----------
    d : array of shape (..., k, 6)
        Deltas of ``k`` consecutive steps (translation, rotation vector).

    Returns
    -------
    positions : float64 array of shape (..., k + 1, 3)
        Wrist positions in the wrist frame of the first step (the first row is zero).
    rotations : float64 array of shape (..., k + 1, 3, 3)
        Wrist orientations relative to the first step (the first is the identity).
    """
    d = np.asarray(d, dtype=np.float64)
    lead, k = d.shape[:-2], d.shape[-2]
    steps = rotvec_to_matrix(d[..., 3:])
    pos = np.zeros(lead + (k + 1, 3))
    rot = np.zeros(lead + (k + 1, 3, 3))
    rot[..., 0, :, :] = np.eye(3)
    for i in range(k):
        pos[..., i + 1, :] = pos[..., i, :] + np.einsum("...ij,...j->...i", rot[..., i, :, :],
                                                         d[..., i, :3])
        rot[..., i + 1, :, :] = rot[..., i, :, :] @ steps[..., i, :, :]
    return pos, rot

