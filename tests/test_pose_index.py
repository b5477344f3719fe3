"""The pose index (Stage I): exact top k of the probed lists, whatever the batch or the shards."""

import numpy as np
import pytest

from simdex.cascade.mine_ray import merge_topk
from simdex.cascade.pose_index import PoseIndex, exact_scores
from simdex.cascade.recall import (
    RecallConfig,
    build_pose_indexes,
    pose_descriptors,
    pose_search,
    query_hands,
    train_pose_indexes,
)


def brute(vectors, ids, q, k):
    ex = exact_scores(vectors, q)
    return ids[np.lexsort((ids, -ex))[:k]]


@pytest.fixture(scope="module")
def real_desc(real_pool):
    ids = np.flatnonzero(np.asarray(real_pool.sample_valid) == 3).astype(np.int64)
    return ids, pose_descriptors(real_pool, ids)


@pytest.mark.parametrize("nlist", [None, 12])
def test_flat_and_ivf_return_the_exact_top_k_of_the_probed_lists(real_desc, nlist, monkeypatch):
    import simdex.cascade.pose_index as pi

    monkeypatch.setattr(pi, "CHUNK", 333)  # several chunks per list: the threshold path runs
    ids, desc = real_desc
    cent = None if nlist is None else PoseIndex.train(desc[::3], nlist, seed=0)
    index = PoseIndex(30, cent).add(ids, desc)
    q = np.concatenate([desc[:3], desc[500:503], desc[1000:1001] + 0.01])  # self-matches, ties
    nprobe = 4
    got, score = index.search(q, 50, nprobe)
    for r in range(len(q)):
        if nlist is None:
            want = brute(desc, ids, q[r], 50)
        else:
            rows = np.concatenate([np.arange(index.offsets[lst], index.offsets[lst + 1])
                                   for lst in index.probe(q[r:r + 1], nprobe)[0]])
            want = brute(index.rows(rows), index.ids[rows], q[r], 50)
        np.testing.assert_array_equal(got[r], want)
        assert np.all(np.diff(score[r]) <= 0)
    # the batch does not change a query's list
    one = np.concatenate([index.search(q[i:i + 2], 50, nprobe)[0] for i in range(0, len(q), 2)])
    np.testing.assert_array_equal(one, got)
    # nor does splitting the vectors into shards that share the centroids
    halves = [PoseIndex(30, cent).add(ids[p], desc[p]).search(q, 50, nprobe)
              for p in np.array_split(np.arange(len(ids)), 3)]
    np.testing.assert_array_equal(merge_topk(halves, 50), got)


def test_ivf_finds_most_of_exact_searchs_neighbours(real_desc):
    ids, desc = real_desc
    q = desc[::97]
    exact = PoseIndex(30).add(ids, desc).search(q, 100)[0]
    ivf = PoseIndex(30, PoseIndex.train(desc, 16, seed=0)).add(ids, desc)
    few, _ = ivf.search(q, 100, nprobe=2)
    most, _ = ivf.search(q, 100, nprobe=8)
    hit = [np.mean([len(np.intersect1d(a, b)) / 100 for a, b in zip(x, exact, strict=True)])
           for x in (few, most)]
    assert hit[0] < hit[1] and hit[1] >= 0.95


def test_one_hand_queries_search_the_samples_with_that_hand(real_pool):
    sv = np.asarray(real_pool.sample_valid)
    indexed = np.flatnonzero(sv > 0).astype(np.int64)
    assert (sv[indexed] == 3).mean() < 1  # the real pool has one-hand samples
    cfg = RecallConfig(exact_max=0, nlist=8, train_size=2000)
    indexes = build_pose_indexes(real_pool, indexed, train_pose_indexes(real_pool, indexed, cfg))
    assert {n: ix.kind for n, ix in indexes.items()} == dict.fromkeys(("both", "left", "right"),
                                                                      "ivf8")
    assert indexes["left"].ntotal == int(((sv[indexed] & 1) > 0).sum())
    q = pose_descriptors(real_pool, indexed[::200])
    q[::3, 15:] = 0   # left hand only
    q[1::3, :15] = 0  # right hand only
    hands = query_hands(q)
    got, score = pose_search(indexes, q, 20, nprobe=8)  # every list: exact
    all_desc = pose_descriptors(real_pool, indexed).astype(np.float16)  # the stored codes
    for r in range(len(q)):
        m = (sv[indexed] & hands[r]) == hands[r]
        np.testing.assert_array_equal(got[r], brute(all_desc[m], indexed[m], q[r], 20))
        assert ((sv[got[r]] & hands[r]) == hands[r]).all()


def test_centroids_and_layout_are_deterministic(real_desc):
    ids, desc = real_desc
    a = PoseIndex(30, PoseIndex.train(desc, 8, seed=3)).add(ids, desc)
    order = np.random.default_rng(0).permutation(len(ids))
    b = PoseIndex(30, PoseIndex.train(desc, 8, seed=3)).add(ids[order], desc[order])
    np.testing.assert_array_equal(a.centroids, b.centroids)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.packed, b.packed)


def test_packed_layout_holds_each_list_dimension_major(real_desc, monkeypatch):
    import simdex.cascade.pose_index as pi

    ids, desc = real_desc
    ix = PoseIndex(30, PoseIndex.train(desc, 8, seed=3), "float16").add(ids, desc)
    by_id = dict(zip(ids.tolist(), range(len(ids)), strict=True))
    rows = ix.rows(np.arange(ix.ntotal))
    # position p holds the vector of sample ids[p], as the codes
    np.testing.assert_array_equal(rows, desc[[by_id[i] for i in ix.ids]].astype(np.float16))
    for lst in range(ix.nlist):
        lo, hi = ix.offsets[lst], ix.offsets[lst + 1]
        blk = ix.list_block(lst)
        assert blk.shape == (30, hi - lo) and np.shares_memory(blk, ix.packed)
        np.testing.assert_array_equal(blk, rows[lo:hi].T)
    np.testing.assert_array_equal(PoseIndex.pack(rows, ix.offsets), ix.packed)
    # a list split into chunks (strided rows of its block) scans to the same lists
    q = desc[::97]
    want = ix.search(q, 40, nprobe=3)
    monkeypatch.setattr(pi, "CHUNK", 101)
    for a, b in zip(ix.search(q, 40, nprobe=3), want, strict=True):
        np.testing.assert_array_equal(a, b)


def test_threads_split_the_batch_without_changing_a_list(real_pool):
    sv = np.asarray(real_pool.sample_valid)
    indexed = np.flatnonzero(sv > 0).astype(np.int64)
    cfg = RecallConfig(exact_max=0, nlist=8, train_size=2000)
    indexes = build_pose_indexes(real_pool, indexed, train_pose_indexes(real_pool, indexed, cfg))
    q = pose_descriptors(real_pool, np.resize(indexed, 1400))  # (repeats are fine)
    q[::4, 15:] = 0  # some one-hand queries too
    assert (query_hands(q) == 3).sum() >= 512  # enough for the bimanual queries to be split
    one = pose_search(indexes, q, 50, nprobe=2)
    two = pose_search(indexes, q, 50, nprobe=2, threads=2)
    np.testing.assert_array_equal(one[0], two[0])
    np.testing.assert_array_equal(one[1], two[1])


def _unit_index(seed: int, n: int, n_train: int, nlist: int, n_queries: int, shift: float
                ) -> tuple[PoseIndex, np.ndarray]:
    """A float16 IVF index of ``n`` random unit vectors (30-D), trained on the first
    ``n_train``, and queries near some of them."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 30)).astype(np.float32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    ix = PoseIndex(30, PoseIndex.train(v[:n_train], nlist, seed=0), "float16")
    ix.add(np.arange(n), v)
    return ix, v[rng.choice(n, n_queries, replace=False)] + shift


def test_threaded_scan_with_compaction_gives_the_single_thread_lists():
    """Many survivors per query (a small k, wide lists) force the buffer's compaction inside
    each thread's run of queries; the lists stay those of one thread, also with more threads
    than queries."""
    ix, q = _unit_index(5, 20000, 4000, 64, 40, 0.01)
    one = ix.search(q, 5, nprobe=64)
    for t in (2, 3):
        got = ix.search(q, 5, nprobe=64, threads=t)
        np.testing.assert_array_equal(got[0], one[0])
        np.testing.assert_array_equal(got[1], one[1])
    few = ix.search(q[:3], 5, nprobe=64, threads=8)
    np.testing.assert_array_equal(few[0], one[0][:3])
    assert (one[0] >= 0).all() and (np.diff(one[1], axis=1) <= 0).all()


def test_sub_runs_and_exact_blocks_do_not_change_a_list(monkeypatch):
    """A thread searches its queries in sub-runs of ``RUN`` and re-scores in blocks of
    ``EXACT_BLOCK`` rows; neither changes a list, and both keep torch's and BLAS's thread
    counts as they found them."""
    import torch
    from threadpoolctl import threadpool_info

    from simdex.cascade import pose_index

    ix, q = _unit_index(7, 6000, 3000, 16, 37, 0.02)
    rng = np.random.default_rng(8)
    one = ix.search(q, 40, nprobe=4)
    before = torch.get_num_threads(), [i["num_threads"] for i in threadpool_info()]
    monkeypatch.setattr(pose_index, "RUN", 5)
    monkeypatch.setattr(pose_index, "EXACT_BLOCK", 7)
    for t in (1, 2):
        got = ix.search(q, 40, nprobe=4, threads=t)
        np.testing.assert_array_equal(got[0], one[0])
        np.testing.assert_array_equal(got[1], one[1])
    assert (torch.get_num_threads(), [i["num_threads"] for i in threadpool_info()]) == before
    # the per-row form of exact_scores is the one-query form, row by row
    rows = rng.choice(6000, 11)  # any rows
    per_row = pose_index.exact_scores(ix.rows(rows), np.repeat(q[:1], 11, axis=0))
    np.testing.assert_array_equal(per_row, pose_index.exact_scores(ix.rows(rows), q[0]))
    assert (one[0] >= 0).all() and (np.diff(one[1], axis=1) <= 0).all()


@pytest.mark.parametrize("codes", ["float16", "float32"])
def test_either_scan_product_returns_the_same_lists(real_desc, codes, monkeypatch):
    """The list scan's product runs on numpy's BLAS or torch's, whichever this machine runs
    faster; the survivors are re-scored exactly, so the lists are the same bytes with either,
    and torch is not used where a user allowed reduced float32 precision."""
    import torch

    from simdex.cascade import pose_index as pi
    from simdex.errors import SimdexError

    ids, desc = real_desc
    index = PoseIndex(30, PoseIndex.train(desc[::3], 12, seed=0), codes=codes).add(ids, desc)
    q = desc[::41] + np.float32(1e-3)
    got = {}
    before = torch.get_float32_matmul_precision()
    try:
        for name in pi.PRODUCTS:
            pi._chosen_product.cache_clear()
            monkeypatch.setenv("SIMDEX_SCAN_PRODUCT", name)
            assert pi.scan_product() is pi.PRODUCTS[name]
            got[name] = index.search(q, 200, nprobe=5)
        for a, b in zip(got["numpy"], got["torch"], strict=True):
            np.testing.assert_array_equal(a, b)
        assert (got["numpy"][0] >= 0).all()
        # unset: timed once, then kept
        pi._chosen_product.cache_clear()
        monkeypatch.delenv("SIMDEX_SCAN_PRODUCT")
        first = pi.scan_product()
        assert first in pi.PRODUCTS.values() and pi._chosen_product.cache_info().misses == 1
        assert pi.scan_product() is first and pi._chosen_product.cache_info().misses == 1
        # bf16 products allowed by the user: numpy's product, never torch's
        pi._chosen_product.cache_clear()
        monkeypatch.setenv("SIMDEX_SCAN_PRODUCT", "torch")
        torch.set_float32_matmul_precision("medium")
        assert pi.scan_product() is pi.PRODUCTS["numpy"]
        torch.set_float32_matmul_precision(before)
        monkeypatch.setenv("SIMDEX_SCAN_PRODUCT", "mkl")
        pi._chosen_product.cache_clear()
        with pytest.raises(SimdexError, match="SIMDEX_SCAN_PRODUCT"):
            pi.scan_product()
    finally:
        torch.set_float32_matmul_precision(before)
        pi._chosen_product.cache_clear()  # later tests time their own choice
