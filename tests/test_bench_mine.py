"""The mining benchmark's references: FAISS exact search and the exhaustive Stage II ranking."""

import numpy as np

from simdex.bench.mine import _exact_topk, exhaustive_top, pose_ranks
from simdex.cascade.mine import anchor_samples
from simdex.cascade.recall import Recall, RecallConfig, pose_descriptors


def test_faiss_reference_equals_the_flat_pose_indexes(real_pool, g1_store):
    a = anchor_samples(g1_store, 50)
    q = pose_descriptors(g1_store, a)
    rec = Recall(RecallConfig(recall_k=200, use_language=False)).build(real_pool)
    assert rec.index_kind == "flat"
    ours = rec.search(q, np.zeros(len(a), int), g1_store.embeddings)[0]
    ref = _exact_topk(real_pool, rec.indexed, q, 200, block=3000)  # several blocks merged
    np.testing.assert_array_equal(ours, ref)
    # the pose rank of a list's i-th sample is i
    r = pose_ranks(real_pool, g1_store, a[:3], [ref[j, [0, 9, 99]] for j in range(3)])
    np.testing.assert_array_equal(r, np.tile([1, 10, 100], 3))


def test_exhaustive_ranking_and_its_motion_recall(real_pool, g1_store):
    a = anchor_samples(g1_store, 200)[:3]
    tops, wall, found = exhaustive_top(real_pool, g1_store, a, 5, motion_k=(20, 500, 5000))
    assert len(tops) == 3 and all(len(t) == 5 for t in tops) and wall > 0
    eps = real_pool.sample_episode
    assert all(len(set(eps[t])) == 5 for t in tops)  # one sample per source episode
    assert 0 <= found[20] <= found[500] <= found[5000] == 1.0


def test_the_pool_build_time_is_one_uninterrupted_builds_and_kept_for_later_runs(tmp_path):
    import shutil

    from simdex.bench.mine import _stores, pool_build
    from simdex.outdir import staging_dir

    w = tmp_path / "w"
    pool, anchors, t1 = _stores(w, 3000, 200, 1)
    rec = pool_build(w)
    assert rec["samples"] == pool.n_samples == 3000 and rec["build_s"] == t1 > 0
    assert not rec["resumed"] and anchors.n_samples > 0
    assert _stores(w, 3000, 200, 1)[2] == t1  # reused: the build's time, not this call's
    # a build resumed after a kill (its staging left behind) has no single build's time
    shutil.rmtree(w / "pool")
    staging_dir(w / "pool").mkdir()
    _, _, t3 = _stores(w, 3000, 200, 1)
    assert pool_build(w) is None and t3 != t1
