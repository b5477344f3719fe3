"""Stage I's compiled survivor pass returns what the numpy pass returns, bit for bit."""

import numpy as np
import pytest

from simdex.cascade.pose_index import PoseIndex, default_scan, exact_scores
from simdex.cascade.pose_scan import finish, new_buffers, scan_scores
from simdex.cascade.recall import (
    RecallConfig,
    build_pose_indexes,
    pose_descriptors,
    pose_search,
    query_hands,
    train_pose_indexes,
)
from simdex.errors import SimdexError


@pytest.fixture(scope="module")
def synth_small(tmp_path_factory):
    from simdex.synth import SynthConfig, synth_pool

    return synth_pool(tmp_path_factory.mktemp("scan") / "pool", 3000, SynthConfig(seed=0),
                      workers=1, shard_samples=1500)


def _same(a, b):
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1].tobytes() == b[1].tobytes()  # float64 scores, bit for bit


def test_numba_and_numpy_scans_return_the_same_bytes_on_a_synthetic_pool(synth_small,
                                                                           monkeypatch):
    import simdex.cascade.pose_index as pi

    sv = np.asarray(synth_small.sample_valid)
    indexed = np.flatnonzero(sv > 0).astype(np.int64)
    cfg = RecallConfig(exact_max=0, nlist=8, train_size=2000)
    indexes = build_pose_indexes(synth_small, indexed,
                                 train_pose_indexes(synth_small, indexed, cfg))
    q = pose_descriptors(synth_small, indexed[::7])
    q[::3, 15:] = 0  # left hand only: the 15-D indexes
    q[1::3, :15] = 0
    assert {3, 1, 2} <= set(query_hands(q).tolist())
    monkeypatch.setattr(pi, "CHUNK", 97)  # lists in several chunks: strided blocks
    for k, nprobe in ((1, 1), (40, 3), (5000, 8)):  # 5000: more than a query probes (pads)
        want = pose_search(indexes, q, k, nprobe, scan="numpy")
        got = pose_search(indexes, q, k, nprobe, scan="numba")
        _same(got, want)
        assert np.all(got[1][:, :-1] >= got[1][:, 1:])  # best first
        _same(pose_search(indexes, q, k, nprobe, threads=2, scan="numba"), want)
    assert (want[0] == -1).any()  # the pads were exercised


@pytest.mark.parametrize("codes", ["float16", "float32"])
def test_ties_duplicates_and_a_flat_index(codes):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(4000, 15)).astype(np.float32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[100:400] = v[0]  # 301 equal vectors: the top k is decided by sample id
    ids = rng.permutation(100_000)[:4000].astype(np.int64)
    q = np.concatenate([v[:20] + 0.01 * rng.normal(size=(20, 15)), v[:1]]).astype(np.float32)
    for cent in (None, PoseIndex.train(v, 16, seed=0)):
        ix = PoseIndex(15, cent, codes).add(ids, v)
        for k in (10, 250):
            _same(ix.search(q, k, 4, scan="numba"), ix.search(q, k, 4, scan="numpy"))
    # the tied block: the smallest ids of the 301, in order
    got, _ = PoseIndex(15, None, codes).add(ids, v).search(q[-1:], 250, scan="numba")
    tied = np.sort(ids[np.r_[0, 100:400]])[:250]
    np.testing.assert_array_equal(got[0], tied)


def test_kernel_scores_are_exact_scores_and_the_buffer_keeps_the_top_k():
    rng = np.random.default_rng(2)
    VT = rng.normal(size=(30, 700)).astype(np.float32)
    q = rng.normal(size=(3, 30)).astype(np.float32)
    ids = np.arange(700, dtype=np.int64)[::-1].copy()
    st = new_buffers(3, 700)  # k = every vector: each is re-scored and kept
    n = scan_scores(q @ VT, np.arange(3), VT, q, ids, *st, 700, 8e-6)
    assert n == 3 * 700 and st[2].tolist() == [700] * 3
    got_ids, got_s = finish(*st[:3], 700)
    for j in range(3):
        ex = exact_scores(VT.T, q[j])
        order = np.lexsort((ids, -ex))
        np.testing.assert_array_equal(got_ids[j], ids[order])
        assert got_s[j].tobytes() == ex[order].tobytes()
    st = new_buffers(3, 5, cap=10)  # a short list: compactions raise the k-th score
    scan_scores(q @ VT, np.arange(3), VT, q, ids, *st, 5, 8e-6)
    assert (st[2] <= 10).all() and np.isfinite(st[3]).all()
    np.testing.assert_array_equal(finish(*st[:3], 5)[0], got_ids[:, :5])
    st = new_buffers(3, 5)  # floored as search floors a query's first chunk: few re-scored
    S = q @ VT
    st[4][:] = np.partition(S, 700 - 5, axis=1)[:, 700 - 5] - 2 * 8e-6
    assert scan_scores(S, np.arange(3), VT, q, ids, *st, 5, 8e-6) < 3 * 700 / 10
    np.testing.assert_array_equal(finish(*st[:3], 5)[0], got_ids[:, :5])
    # more ties at the k-th score than the buffer holds: the k smallest ids stay
    VT[:] = VT[:, :1]
    st = new_buffers(1, 3, cap=6)
    scan_scores(q[:1] @ VT, np.arange(1), VT, q[:1], ids, *st, 3, 8e-6)
    np.testing.assert_array_equal(finish(*st[:3], 3)[0][0], [0, 1, 2])


def test_scan_is_chosen_by_argument_or_environment(monkeypatch):
    ix = PoseIndex(15).add(np.arange(3), np.eye(3, 15, dtype=np.float32))
    with pytest.raises(ValueError, match="scan must be one of"):
        ix.search(np.eye(1, 15, dtype=np.float32), 1, scan="blas")
    monkeypatch.setenv("SIMDEX_POSE_SCAN", "numpy")
    assert default_scan() == "numpy"
    monkeypatch.setenv("SIMDEX_POSE_SCAN", "fast")
    with pytest.raises(SimdexError, match="SIMDEX_POSE_SCAN"):
        default_scan()
