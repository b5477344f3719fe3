"""Representation: invariance to rigid motion, deltas integrate back, the left/right mirror."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from simdex import layout
from simdex.representation import (
    canonical_axes,
    integrate_deltas,
    retarget,
    se3,
    se3_inverse,
    transform_points,
)
from simdex.sources.egodex import EGODEX_AXES


def random_sequence(rng: np.random.Generator, n: int):
    """Smooth random wrist poses (n, 2, 4, 4) and fingertips (n, 2, 5, 3)."""
    t = np.linspace(0, 1, n)[:, None]
    rv = np.cumsum(rng.normal(scale=0.05, size=(n, 2, 3)), axis=0)
    R = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, 2, 3, 3)
    o = rng.normal(scale=0.3, size=(1, 2, 3)) + np.sin(6 * t)[:, :, None] * rng.normal(
        scale=0.1, size=(1, 2, 3))
    tips_local = rng.normal(loc=0.1, scale=0.03, size=(n, 2, 5, 3))
    T = se3(R, o)
    tips = transform_points(T, tips_local)
    return T, tips


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 40))
def test_shared_action_invariant_to_one_rigid_transform(seed, n):
    rng = np.random.default_rng(seed)
    T, tips = random_sequence(rng, n)
    G = se3(Rotation.random(random_state=seed).as_matrix(), rng.normal(scale=5.0, size=3))
    a = retarget(T, tips, EGODEX_AXES).action
    b = retarget(G @ T, transform_points(G[None, None], tips), EGODEX_AXES).action
    np.testing.assert_allclose(a, b, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 40))
def test_deltas_integrate_back_to_the_trajectory(seed, n):
    rng = np.random.default_rng(seed)
    T, tips = random_sequence(rng, n)
    out = retarget(T, tips, EGODEX_AXES)
    for h in range(2):
        d = out.action[:, layout.delta_slice(h)].astype(np.float64)
        pos, rot = integrate_deltas(d[:-1])
        # ground truth: every wrist pose expressed in the first canonical wrist frame
        W = np.zeros((n, 4, 4))
        W[:, :3, :4] = out.wrist[:, h]
        W[:, 3, 3] = 1
        rel = se3_inverse(W[0]) @ W
        np.testing.assert_allclose(pos, rel[:, :3, 3], atol=1e-5)
        np.testing.assert_allclose(rot, rel[:, :3, :3], atol=1e-5)


def test_canonical_axes_mirror_left_into_right():
    # EgoDex: the left hand's wrist-local coordinates are the right's negated.
    assert np.linalg.det(EGODEX_AXES[0]) < 0 < np.linalg.det(EGODEX_AXES[1])
    joint_right_native = np.array([-0.14, -0.05, -0.004])
    joint_left_native = -joint_right_native
    np.testing.assert_allclose(EGODEX_AXES[0].T @ joint_left_native,
                               EGODEX_AXES[1].T @ joint_right_native, atol=1e-12)
    # x toward the middle knuckle, y the palm side (fingers curl toward +y)
    mk = EGODEX_AXES[1].T @ np.array([-0.087, 0.002, 0.008])
    assert mk[0] > 0.08 and abs(mk[1]) < 0.01 and abs(mk[2]) < 0.01
    tip = EGODEX_AXES[1].T @ np.array([-0.138, -0.056, -0.004])
    assert tip[1] > 0.03


def test_mirrored_motion_gives_the_same_action():
    """A left hand doing the mirror image of a right hand's motion gives the same numbers."""
    rng = np.random.default_rng(3)
    T, tips = random_sequence(rng, 20)
    P = np.diag([-1.0, 1.0, 1.0])  # mirror the world left-right
    axes_r = canonical_axes([1, 0, 0], [1, 0, 0.3], [1, 0, -0.3], "right")
    axes_l = canonical_axes(P @ [1, 0, 0], P @ [1, 0, 0.3], P @ [1, 0, -0.3], "left")
    # mirrored hand: positions P·x, native frames P·R·P (a proper rotation again)
    Tm = T.copy()
    Tm[:, 1, :3, :3] = P @ T[:, 1, :3, :3] @ P
    Tm[:, 1, :3, 3] = T[:, 1, :3, 3] @ P
    tm = tips.copy()
    tm[:, 1] = tips[:, 1] @ P
    a = retarget(T[:, [1, 1]], tips[:, [1, 1]], np.stack([axes_r, axes_r])).action
    b = retarget(Tm[:, [1, 1]], tm[:, [1, 1]], np.stack([axes_l, axes_l])).action
    np.testing.assert_allclose(a[:, layout.tips_slice(0)], b[:, layout.tips_slice(0)], atol=1e-9)
    np.testing.assert_allclose(a[:, layout.delta_slice(0)], b[:, layout.delta_slice(0)],
                               atol=1e-6)


def test_layout_names_every_dimension_once():
    assert len(set(layout.ACTION_NAMES)) == layout.ACTION_DIM == 88
    assert layout.ACTION_NAMES[layout.finger_slice(1, 2)][0] == "p_right.middle_x"
    assert layout.ACTION_NAMES[layout.delta_slice(0)][3] == "d_left.rot_x"
    assert layout.tips_slice(1).stop == layout.SHARED_DIM
