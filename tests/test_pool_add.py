"""`simdex pool add`: a pool grows by appending episodes, and mines as if built at once."""

import logging
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import EGODEX, copy_episodes

from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.recall import RecallConfig
from simdex.errors import SimdexError
from simdex.io import read_json
from simdex.pool import Pool
from simdex.store import write_sealed

ALL = sorted(p.relative_to(EGODEX).as_posix() for p in EGODEX.rglob("*.hdf5"))
FIRST, LATER = ALL[:8], ALL[8:]  # the later ones sort after: a union build has the same order


@pytest.fixture(scope="module")
def grown(tmp_path_factory):
    """A pool built from 8 episodes then grown by the other 5, and one built from all 13."""
    tmp = tmp_path_factory.mktemp("grow")
    root = copy_episodes(tmp / "root", FIRST)
    Pool.build(root, tmp / "pool", workers=1)
    base = Pool.open(tmp / "pool")
    copy_episodes(root, LATER)
    pool, report = Pool.add(tmp / "pool", [root], workers=1)
    union = Pool.build(root, tmp / "union", workers=1)
    return base, pool, report, union


def test_grown_pool_equals_the_pool_built_from_the_union(grown):
    base, pool, report, union = grown
    assert report["added"] == LATER and report["episodes_before"] == 8
    assert [p for p, _ in report["skipped"]] == FIRST  # the first 8 were already in it
    assert pool.n_episodes == 13 and pool.n_samples == union.n_samples
    for name in ("frames/action.npy", "frames/valid.npy", "frames/wrist.npy",
                 "samples/episode.npy", "samples/start.npy", "samples/valid.npy",
                 "samples/motion.npy", "instructions.parquet", "errors.parquet"):
        assert (pool.path / name).read_bytes() == (union.path / name).read_bytes(), name
    assert pool.episodes.drop(["metadata"]).equals(union.episodes.drop(["metadata"]))
    # MiniLM's batch rounding: the new instructions were embedded in another batch
    np.testing.assert_allclose(pool.embeddings, union.embeddings, atol=1e-6)
    assert pool.manifest["grown_from"]["n_samples"] == base.n_samples
    # the old samples keep their ids
    n = base.n_samples
    np.testing.assert_array_equal(np.asarray(pool.sample_start[:n]), base.sample_start)


def test_mining_a_grown_pool_gives_the_union_pools_bytes(grown, g1_store, tmp_path):
    _, pool, _, union = grown
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=40,
                     recall=RecallConfig(recall_k=200))
    a = mine(g1_store, pool, tmp_path / "grown", cfg, index_dir=tmp_path / "ix_grown")
    b = mine(g1_store, union, tmp_path / "union", cfg, index_dir=tmp_path / "ix_union")
    assert b["counts"]["mined"] == a["counts"]["mined"]
    assert a["counts"]["mined"] > 0
    for name in ("candidates.parquet", "mined.parquet"):
        assert pq.read_table(tmp_path / "grown" / name).equals(
            pq.read_table(tmp_path / "union" / name)), name


def test_adding_again_skips_and_a_changed_file_is_an_error(grown, tmp_path):
    _, pool, _, _ = grown
    work = tmp_path / "p"
    shutil.copytree(pool.path, work)
    src = Pool.open(work).manifest["source_root"]
    same, rep = Pool.add(work, [src])
    assert rep["added"] == [] and len(rep["skipped"]) == 13 and same.n_episodes == 13
    # copy the root, change one file's bytes under the same path, point a pool copy at it
    root = tmp_path / "root2"
    shutil.copytree(src, root)
    m = work / "manifest.json"
    write_sealed(m, {**read_json(m), "source_root": str(root)})  # as if moved, resealed
    target = root / LATER[0]
    data = bytearray(target.read_bytes())
    data[-1] ^= 1
    target.write_bytes(bytes(data))
    with pytest.raises(SimdexError, match=f"{target}: already in the pool, but its bytes "
                                          "changed"):
        Pool.add(work, [root])


def test_an_interrupted_add_leaves_the_pool_and_resumes(tmp_path, monkeypatch, caplog):
    import simdex.store

    root = copy_episodes(tmp_path / "root", FIRST[:3])
    Pool.build(root, tmp_path / "pool", workers=1)
    copy_episodes(root, LATER[:2])
    real = simdex.store.assemble

    def killed(*a, **k):
        raise KeyboardInterrupt  # as a kill between the shards and the assembly

    monkeypatch.setattr(simdex.store, "assemble", killed)
    with pytest.raises(KeyboardInterrupt):
        Pool.add(tmp_path / "pool", [root], workers=1)
    assert Pool.open(tmp_path / "pool").n_episodes == 3  # unchanged, still readable
    monkeypatch.setattr(simdex.store, "assemble", real)
    with caplog.at_level(logging.INFO, logger="simdex.build"):
        pool, rep = Pool.add(tmp_path / "pool", [root], workers=1)
    assert "pool add: 1 shards (1 reused)" in caplog.text
    assert pool.n_episodes == 5 and rep["added"] == LATER[:2]


def test_the_persisted_ivf_index_is_extended_with_its_centroids(tmp_path, g1_store):
    from simdex.cascade.recall import Recall, build_pose_indexes

    root = copy_episodes(tmp_path / "root", FIRST)
    Pool.build(root, tmp_path / "pool", workers=1)
    cfg = RecallConfig(recall_k=60, use_language=False, exact_max=0, nlist=8, train_size=2000)
    ix = tmp_path / "pool" / "indexes"
    old = Recall(cfg).build(Pool.open(tmp_path / "pool"), index_dir=ix)
    assert old.index_status == "built"
    copy_episodes(root, LATER)
    pool, _ = Pool.add(tmp_path / "pool", [root], workers=1)
    assert (pool.path / "indexes").is_dir()  # kept across the swap
    rec = Recall(cfg).build(pool, index_dir=pool.path / "indexes")
    assert rec.index_status == "extended"
    want = build_pose_indexes(pool, rec.indexed,
                              {n: i.centroids for n, i in old.indexes.items()})
    for name, w in want.items():
        np.testing.assert_array_equal(rec.indexes[name].ids, w.ids)
        np.testing.assert_array_equal(rec.indexes[name].packed, w.packed)
    assert len(list((pool.path / "indexes").glob("pose-*"))) == 1  # the old set is removed
    again = Recall(cfg).build(pool, index_dir=pool.path / "indexes")
    assert again.index_status == "loaded"
