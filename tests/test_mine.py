"""The mining cascade on real data: real G1 anchors, the real EgoDex pool, real FAISS and MiniLM."""

from __future__ import annotations

import filecmp
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from simdex.cascade.mine import MineConfig, anchor_samples, mine, sample_random
from simdex.cascade.ranking import (
    COMPONENTS,
    batch_dedup,
    batch_ranks,
    best_time_scale,
    component_distances,
    dedup_by_episode,
    fused_ranks,
    motion_features,
    stable_argsort,
    stage2_order,
)
from simdex.cascade.recall import Recall, RecallConfig, pose_descriptors, query_hands
from simdex.cascade.run import Run
from simdex.errors import SimdexError

FAST = dict(anchor_stride=60, batch=64)


def cfg(**kw) -> MineConfig:
    return MineConfig(**{**FAST, **kw})


@pytest.fixture(scope="module")
def g1_run(g1_store, real_pool, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    mine(g1_store, real_pool, out, cfg(recall=RecallConfig(recall_k=500)))
    return Run.open(out)


def test_run_outputs_and_schema(g1_run, g1_store, real_pool):
    info = g1_run.info
    from simdex.cascade.idle import is_idle

    every = anchor_samples(g1_store, 60)
    idle = is_idle(g1_store.motion[every])
    assert 0 < idle.sum() < len(every) // 2  # the waits of the G1 demos
    assert info["counts"]["anchors"] == len(every) - idle.sum()
    assert info["idle"] == {"idle_anchors": int(idle.sum()), "anchors_total": len(every),
                            "idle_pool_samples": int(is_idle(real_pool.motion).sum()),
                            "skipped": True}
    # no idle anchor is mined, and no idle human window is mined for the moving ones
    a_ids = g1_store.sample_id(g1_run.candidates.column("anchor_episode").to_numpy(),
                               g1_run.candidates.column("anchor_frame").to_numpy())
    assert not is_idle(g1_store.motion[a_ids]).any()
    assert not is_idle(real_pool.motion[g1_run.samples()]).any()
    assert set(info["time_s"]) >= {"index", "recall", "rank", "rerank"}
    assert all(v > 0 for v in info["peak_rss_bytes"].values())
    cand = g1_run.candidates
    for col in ("anchor_episode", "anchor_frame", "episode", "start_frame", "stage", "rank",
                "score"):
        assert col in cand.column_names
    mined = g1_run.mined
    for col in ("episode", "start_frame", "best_rank", "n_anchors", "score"):
        assert col in mined.column_names
    # every mined window exists in the pool and has a valid hand
    s = g1_run.samples()
    assert (real_pool.sample_id(mined.column("episode").to_numpy(),
                                mined.column("start_frame").to_numpy()) == s).all()
    assert (np.asarray(real_pool.sample_valid)[s] > 0).all()
    # per anchor and stage: ranks 1..k, at most one sample per source episode
    rows = cand.to_pylist()
    by = {}
    for r in rows:
        by.setdefault((r["anchor_episode"], r["anchor_frame"], r["stage"]), []).append(r)
    for (_, _, stage), rs in by.items():
        if stage != "recall":
            assert sorted(r["rank"] for r in rs) == list(range(1, len(rs) + 1))
            assert len({r["episode"] for r in rs}) == len(rs)
    # anchors with video get flow scores; the rest keep Stage II order and are marked
    rr = [r for r in rows if r["stage"] == "rerank"]
    with_video = set(np.flatnonzero(g1_store.column("has_video")))
    assert any(not r["no_video"] for r in rr if r["anchor_episode"] in with_video)
    assert all(r["no_video"] for r in rr if r["anchor_episode"] not in with_video)


def test_same_bytes_and_resume_after_kill(g1_run, g1_store, real_pool, tmp_path):
    # kill a run after some batches, then resume it on one thread instead of one per core
    # (Stage II and its tables on threads): the tables are those of the uninterrupted run
    killed = tmp_path / "killed"
    code = ("from simdex.cascade.mine import mine, MineConfig; "
            "from simdex.cascade.recall import RecallConfig; "
            f"mine({str(g1_store.path)!r}, {str(real_pool.path)!r}, {str(killed)!r}, "
            "MineConfig(anchor_stride=60, batch=8, recall=RecallConfig(recall_k=500)))")
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 180
    while time.time() < deadline and len(list(killed.glob("_work/batch-*.parquet"))) < 2:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert not (killed / "mined.parquet").exists()
    mine(g1_store, real_pool, killed, cfg(batch=8, threads=1,
                                          recall=RecallConfig(recall_k=500)))
    for f in ("candidates.parquet", "mined.parquet"):
        assert filecmp.cmp(g1_run.path / f, killed / f, shallow=False)


def test_worker_processes_give_the_same_bytes(g1_run, g1_store, real_pool, tmp_path,
                                             monkeypatch):
    import simdex.cascade.mine as mine_mod

    # the bundled data is below the sizes that start workers: lower them for this run
    monkeypatch.setattr(mine_mod, "PROCESS_MIN_ANCHORS", 0)
    monkeypatch.setattr(mine_mod, "PROCESS_MIN_POOL", 0)
    out = tmp_path / "procs"
    info = mine(g1_store, real_pool, out, cfg(threads=2, recall=RecallConfig(recall_k=500)))
    assert info["time_s"]["workers"] > 0  # the workers ran (and the aligned robot in them)
    assert info["page_faults"]["recall"]["minor"] > 0  # the workers' page faults came back
    for f in ("candidates.parquet", "mined.parquet"):
        assert filecmp.cmp(g1_run.path / f, out / f, shallow=False)


def test_a_script_without_a_main_guard_mines_on_threads(g1_run, g1_store, real_pool,
                                                        tmp_path):
    # spawned workers re-run the script; its second mine of the same directory is refused
    # there, the pool breaks, and Stages I and II go on in the parent on threads (Stage III's
    # flow workers need the guard, as the README says: left out here)
    out = tmp_path / "unguarded"
    ref = tmp_path / "ref"
    mine(g1_store, real_pool, ref, cfg(stages=("recall", "rank"),
                                      recall=RecallConfig(recall_k=500)))
    script = tmp_path / "unguarded.py"
    script.write_text(
        "import simdex.cascade.mine as m\n"
        "from simdex.cascade.recall import RecallConfig\n"
        "m.PROCESS_MIN_ANCHORS = m.PROCESS_MIN_POOL = 0\n"
        f"m.mine({str(g1_store.path)!r}, {str(real_pool.path)!r}, {str(out)!r}, "
        "m.MineConfig(anchor_stride=60, batch=64, threads=2, stages=('recall', 'rank'), "
        "recall=RecallConfig(recall_k=500)))\n")
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "mining on threads in this process" in res.stderr
    for f in ("candidates.parquet", "mined.parquet"):
        assert filecmp.cmp(ref / f, out / f, shallow=False)


def test_stage2_matches_a_direct_computation(g1_store, real_pool):
    """Ranks from the vectorised features equal a plain per-pair computation of the definitions."""
    anchors = anchor_samples(g1_store, 200)[:3]
    cand = np.flatnonzero(np.asarray(real_pool.sample_valid) == 3)[::7][:60]
    A, C = motion_features(g1_store, anchors), motion_features(real_pool, cand)
    from simdex.layout import delta_slice, tips_slice
    from simdex.store import unpack_wrist

    def feats(store, s):
        st = store.sample_start[s]
        w = np.asarray(store.action[st:st + 31], np.float64)
        out = []
        for h in range(2):
            d = w[:30, delta_slice(h)]
            fg = w[:30, tips_slice(h)]
            fg = fg / np.linalg.norm(fg[0])
            W = unpack_wrist(store.wrist[st:st + 31]).astype(np.float64)[:, h]
            ee = (W[:, :, 3] - W[0, :, 3]) @ W[0, :, :3]
            out.append([np.linalg.norm(d[:, :3], axis=1), np.linalg.norm(d[:, 3:], axis=1),
                        fg, ee])
        return out

    for i, a in enumerate(anchors):
        fa = feats(g1_store, a)
        ref = np.zeros((4, len(cand)))
        for j, c in enumerate(cand):
            fc = feats(real_pool, c)
            for h in range(2):
                if g1_store.sample_valid[a] & (1 << h):
                    for k in range(4):
                        ref[k, j] += np.linalg.norm(fa[h][k] - fc[h][k])
        got = component_distances(A, i, C)
        np.testing.assert_allclose(got, ref, rtol=2e-3, atol=2e-4)
        assert len(COMPONENTS) == 4
        ranks, total = fused_ranks(got)
        assert (ranks.sum(axis=0) == total).all() and set(ranks[0]) == set(range(1, 61))


def test_compiled_distances_equal_numpys_four_passes():
    """The compiled loop (one pass per candidate row) against the numpy formula it replaced:
    the gathered rows' difference, squared, summed per component; a NaN in a hand the
    candidate lacks stays behind the +inf of the missing hand."""
    from simdex.cascade.ranking import BOUNDS, FEATURE_DIM, MotionFeatures

    rng = np.random.default_rng(0)
    flat = rng.normal(size=(300, 2, FEATURE_DIM)).astype(np.float32)
    valid = np.full(300, 3, np.uint8)
    valid[7] = 1  # no right hand: its features are garbage
    flat[7, 1] = np.nan
    cand = MotionFeatures(flat, valid, None)
    anchor = MotionFeatures(flat[[3]] + 0.1, np.array([3], np.uint8), None)
    rows = rng.choice(300, 120)
    rows[5] = 7
    got = component_distances(anchor, 0, cand, rows)
    want = np.zeros((4, len(rows)))
    for h in range(2):
        diff = flat[rows, h] - anchor.flat[0, h]
        sq = np.add.reduceat(diff * diff, BOUNDS, axis=1)
        miss = (valid[rows] & (1 << h)) == 0
        want += np.where(miss[None], np.inf, np.sqrt(sq.T))
    assert np.isinf(got[:, 5]).all() and not np.isnan(got).any()
    np.testing.assert_allclose(got, want, rtol=1e-5)
    np.testing.assert_array_equal(component_distances(anchor, 0, cand)[:, rows], got)


def test_dedup_keeps_the_best_of_each_episode():
    order = np.array([3, 0, 2, 1, 4])
    episodes = np.array([7, 7, 5, 5, 9])
    np.testing.assert_array_equal(dedup_by_episode(order, episodes, 10), [3, 0, 4])
    np.testing.assert_array_equal(dedup_by_episode(order, episodes, 2), [3, 0])


def test_stable_argsort_is_numpys_stable_argsort():
    """Rows whose only ties are +inf take the unstable sort with the +inf entries put in
    index order, rows with another tie (equal values, NaNs) the stable sort: every row is
    ordered as ``kind="stable"`` orders it."""
    rng = np.random.default_rng(3)
    x = rng.random((6, 4, 300))                      # continuous: no ties in most rows
    x[0, 1, 250:] = np.inf                           # pads
    x[0, 2, rng.integers(0, 300, 60)] = np.inf       # +inf anywhere in the row
    x[5, :, ::7] = np.inf
    x[5, 3, 11] = np.nan                             # a NaN beside +inf
    x[1, 2, rng.integers(0, 300, 40)] = 0.5          # equal values
    x[2, 0, [3, 200]] = np.nan                       # two NaNs
    x[3, 3, 17] = np.nan                             # one NaN: no tie
    x[4] = rng.integers(0, 5, (4, 300))              # ties everywhere
    want = np.argsort(x, axis=-1, kind="stable")
    np.testing.assert_array_equal(stable_argsort(x), want)
    np.testing.assert_array_equal(stable_argsort(x[:, :, ::-1]),
                                  np.argsort(x[:, :, ::-1], axis=-1, kind="stable"))
    for n in (0, 1, 2):
        y = rng.random((3, n))
        np.testing.assert_array_equal(stable_argsort(y), np.argsort(y, axis=-1, kind="stable"))


def test_batched_stage2_equals_each_anchor_alone():
    """The batch's row-wise ranks and deduplication give what each anchor gets alone, ties
    (equal and infinite distances, equal rank sums) and short lists included."""
    rng = np.random.default_rng(0)
    K = 40
    for n_scales in (1, 3):
        per_scale = [[] for _ in range(n_scales)]
        lengths = [40, 0, 1, 17, 40, 25]
        for n in lengths:
            base = rng.integers(0, 6, (4, n)).astype(float)  # many ties
            base[:, rng.random(n) < 0.2] = np.inf             # a hand the candidate lacks
            for s in range(n_scales):
                d = base if s == 0 else np.where(rng.random((4, n)) < 0.5, base,
                                                 base + rng.integers(-2, 3, (4, n)))
                per_scale[s].append((np.arange(n), d))
        n, ranks, rsum, scale = batch_ranks(per_scale, K)
        episodes = rng.integers(0, 8, (len(lengths), K))
        order = np.argsort(rsum, axis=1, kind="stable")
        rows, cols, place = batch_dedup(order, episodes, n, keep=5)
        for i, m in enumerate(lengths):
            r1, s1, w1 = best_time_scale([per_scale[s][i][1] for s in range(n_scales)])
            np.testing.assert_array_equal(ranks[i, :, :m], r1)
            np.testing.assert_array_equal(rsum[i, :m], s1)
            np.testing.assert_array_equal(scale[i, :m], w1)
            o1 = stage2_order(s1)
            np.testing.assert_array_equal(order[i, :m], o1)
            want = dedup_by_episode(o1, episodes[i, :m], 5)
            np.testing.assert_array_equal(order[i, cols[rows == i]], want)
            np.testing.assert_array_equal(place[rows == i], np.arange(1, len(want) + 1))
    with pytest.raises(ValueError, match="prefixes"):
        batch_ranks([[(np.array([0, 2]), np.zeros((4, 2)))]], 4)


def test_score_then_tie_order_is_lexsort():
    """The fusion's two-unstable-sort order equals lexsort by (score, tie), many equal scores
    and an infinite padding included."""
    from simdex.cascade.recall import _order_by_score_then_tie

    rng = np.random.default_rng(3)
    key = -1.0 / (60 + rng.integers(1, 30, (50, 400)))  # few distinct scores: many ties
    key[:, 350:] = np.inf
    tie = np.stack([rng.permutation(10**6)[:400] for _ in range(50)])
    got = _order_by_score_then_tie(key, tie)
    want = np.lexsort((tie, key), axis=1)
    np.testing.assert_array_equal(got[:, :350], want[:, :350])


def test_batched_fusion_equals_each_anchor_alone(real_pool, g1_store):
    """Recall fuses a whole batch with row-wise sorts: each anchor's four arrays are those it
    gets when fused alone, with one or several instructions in the batch."""
    rec = Recall(RecallConfig(recall_k=120, pose_k=80, lang_k=90)).build(real_pool)
    anchors = anchor_samples(g1_store, 97)[:12]
    q = pose_descriptors(g1_store, anchors)
    emb = np.concatenate([g1_store.embeddings, real_pool.embeddings[:2]])
    instr = np.arange(12) % 3
    from simdex.cascade.recall import pose_search

    pose_ids = pose_search(rec.indexes, q, 80, rec.config.nprobe)[0]
    pose_ids[3, 50:] = -1  # a short pose list
    got = rec.fuse(pose_ids, instr, emb)
    # both lists vote, and some candidates are in one list only
    assert ((got[2] > 0) & (got[3] > 0)).any() and ((got[2] == 0) & (got[0] >= 0)).any()
    for i in range(12):
        alone = rec.fuse(pose_ids[i:i + 1], instr[i:i + 1], emb)
        for g, a in zip(got, alone, strict=True):
            np.testing.assert_array_equal(g[i], a[0])
    rec.threads = 3  # blocks of rows fused on three threads: the same arrays
    for g, t in zip(got, rec.fuse(pose_ids, instr, emb), strict=True):
        np.testing.assert_array_equal(g, t)
    # without language: the pose list, in its own order
    pose_only = Recall(RecallConfig(recall_k=80, use_language=False)).build(real_pool)
    cand, _, prank, lrank = pose_only.fuse(pose_ids, instr, emb)
    np.testing.assert_array_equal(cand, pose_ids)
    assert (lrank == 0).all() and (prank[cand >= 0] == np.nonzero(cand >= 0)[1] + 1).all()


def test_ivf_recall_against_exact_search(real_pool, g1_store):
    """The IVF index (forced on this small pool) finds ≥ 0.95 of exact search's neighbours."""
    queries = pose_descriptors(g1_store, anchor_samples(g1_store, 40))
    exact = Recall(RecallConfig(recall_k=50, use_language=False)).build(real_pool)
    ivf = Recall(RecallConfig(recall_k=50, use_language=False, exact_max=0, nlist=16,
                              nprobe=8, train_size=1000)).build(real_pool)
    assert exact.index_kind == "flat" and ivf.index_kind.startswith("both=ivf16,left=ivf16")
    e = exact.search(queries, np.zeros(len(queries), int), g1_store.embeddings)[0]
    f = ivf.search(queries, np.zeros(len(queries), int), g1_store.embeddings)[0]
    overlap = np.mean([len(np.intersect1d(a, b)) / len(a) for a, b in zip(e, f, strict=True)])
    assert overlap >= 0.95
    # and the flat indexes give exactly brute force over the samples that have the anchor's
    # hands: score desc (float64), then sample id
    desc = pose_descriptors(real_pool, exact.indexed).astype(np.float16).astype(np.float64)
    have = np.asarray(real_pool.sample_valid)[exact.indexed]
    hands = query_hands(queries)
    assert set(hands) >= {3}
    for q, h, got in zip(queries.astype(np.float64), hands, e, strict=True):
        m = (have & h) == h
        sc, ids = desc[m] @ q, exact.indexed[m]
        want = ids[np.lexsort((ids, -sc))[:50]]
        np.testing.assert_array_equal(got[:50], want)


def test_language_ranks_follow_instruction_similarity(real_pool, g1_store):
    rec = Recall(RecallConfig(recall_k=200, use_pose=False)).build(real_pool)
    q = pose_descriptors(g1_store, anchor_samples(g1_store, 500)[:2])
    cand, _, prank, lrank = rec.search(q, np.zeros(2, int), g1_store.embeddings)
    assert (prank == 0).all() and (lrank[cand >= 0] > 0).all()
    sims = (g1_store.embeddings @ real_pool.embeddings.T)[0]
    s = sims[real_pool.sample_instruction(cand[0][cand[0] >= 0])]
    assert (np.diff(s) <= 1e-6).all()  # most similar instructions first
    assert s[0] == pytest.approx(sims.max(), abs=1e-6)


def test_ablations_budget_and_errors(g1_store, real_pool, tmp_path):
    run = mine(g1_store, real_pool, tmp_path / "pose", cfg(stages=("recall", "rank"),
                                                            budget=5,
                                                            recall=RecallConfig(
                                                                use_language=False)))
    assert run["counts"]["mined"] == 5
    m = pq.read_table(tmp_path / "pose" / "mined.parquet")
    assert m.column("best_rank").to_pylist() == sorted(m.column("best_rank").to_pylist())
    run = mine(g1_store, real_pool, tmp_path / "lang", cfg(stages=("recall",),
                                                            recall=RecallConfig(use_pose=False)))
    assert run["counts"]["mined"] > 0 and "rank" not in run["time_s"]
    with pytest.raises(SimdexError, match="prefix"):
        MineConfig(stages=("rank",))
    with pytest.raises(SimdexError, match="recall needs pose or language"):  # refused up front
        RecallConfig(use_pose=False, use_language=False)


def test_sample_random_is_seeded_and_in_the_mined_schema(real_pool, tmp_path):
    a = sample_random(real_pool, 100, 3, tmp_path / "a")
    sample_random(real_pool, 100, 3, tmp_path / "b")
    sample_random(real_pool, 100, 4, tmp_path / "c")
    assert a["counts"]["mined"] == 100
    assert filecmp.cmp(tmp_path / "a/mined.parquet", tmp_path / "b/mined.parquet", shallow=False)
    ra, rc = Run.open(tmp_path / "a"), Run.open(tmp_path / "c")
    assert set(ra.samples()) != set(rc.samples())
    assert ra.mined.column_names[:7] == ["sample", "episode", "start_frame", "task",
                                         "best_rank", "n_anchors", "score"]
    with pytest.raises(SimdexError, match="cannot draw"):
        sample_random(real_pool, 10**9, 0, tmp_path / "d")
