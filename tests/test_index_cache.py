"""Persisted pose indexes: built once beside the pool, loaded after, never used when wrong."""

import json
import logging
import shutil

import numpy as np
import pytest

from simdex.cascade.index_cache import find_set, index_settings, settings_key
from simdex.cascade.recall import Recall, RecallConfig, pose_descriptors

IVF = RecallConfig(recall_k=60, use_language=False, exact_max=0, nlist=8, train_size=2000)


def queries(store):
    return pose_descriptors(store, np.arange(0, store.n_samples, 150))


def search(rec, store):
    q = queries(store)
    return rec.search(q, np.zeros(len(q), int), store.embeddings)[0]


@pytest.fixture
def pool_copy(real_pool, tmp_path):
    """A private copy of the real pool (tests write indexes beside it)."""
    from simdex.pool import Pool

    shutil.copytree(real_pool.path, tmp_path / "pool",
                    ignore=shutil.ignore_patterns("indexes"))  # other tests' saved indexes
    return Pool.open(tmp_path / "pool")


@pytest.mark.parametrize("cfg", [RecallConfig(recall_k=60, use_language=False), IVF],
                         ids=["flat", "ivf"])
def test_saved_index_equals_the_in_memory_one_and_is_loaded_next_time(pool_copy, g1_store, cfg):
    memory = Recall(cfg).build(pool_copy)
    first = Recall(cfg).build(pool_copy, index_dir=pool_copy.path / "indexes")
    second = Recall(cfg).build(pool_copy, index_dir=pool_copy.path / "indexes")
    assert (memory.index_status, first.index_status, second.index_status) == (
        "memory", "built", "loaded")
    for name, ix in memory.indexes.items():
        got = second.indexes[name]
        assert isinstance(got.packed, np.memmap) and got.packed.dtype == np.float16
        np.testing.assert_array_equal(got.ids, ix.ids)
        np.testing.assert_array_equal(got.packed, ix.packed)
        np.testing.assert_array_equal(got.offsets, ix.offsets)
        if ix.centroids is not None:
            np.testing.assert_array_equal(got.centroids, ix.centroids)
    want = search(memory, g1_store)
    np.testing.assert_array_equal(search(first, g1_store), want)
    np.testing.assert_array_equal(search(second, g1_store), want)
    assert second.index_kind == memory.index_kind


def _only_set(root):
    sets = sorted(root.glob("pose-*"))
    assert len(sets) == 1
    return sets[0]


@pytest.mark.parametrize("damage", ["flip", "truncate", "index.json", "missing", "version 1"])
def test_a_damaged_index_is_reported_and_rebuilt(pool_copy, g1_store, caplog, damage):
    root = pool_copy.path / "indexes"
    want = search(Recall(IVF).build(pool_copy, index_dir=root), g1_store)
    d = _only_set(root)
    f = d / "both.vectors.npy"
    if damage == "flip":  # one byte in the middle: the probes or the full sha256 see it
        data = bytearray(f.read_bytes())
        data[len(data) // 2] ^= 0xFF
        f.write_bytes(bytes(data))
    elif damage == "truncate":
        f.write_bytes(f.read_bytes()[:-100])
    elif damage == "index.json":
        (d / "index.json").write_text("{not json")
    elif damage == "version 1":  # the row-major layout of before: not read as today's
        info = json.loads((d / "index.json").read_text())
        (d / "index.json").write_text(json.dumps({**info, "version": 1}))
    else:
        (d / "left.ids.npy").unlink()
    with caplog.at_level(logging.WARNING, logger="simdex.cascade.recall"):
        rec = Recall(IVF).build(pool_copy, index_dir=root)
    assert rec.index_status == "built"
    assert "rebuilding the index" in caplog.text and str(d) in caplog.text
    np.testing.assert_array_equal(search(rec, g1_store), want)
    assert Recall(IVF).build(pool_copy, index_dir=root).index_status == "loaded"


def test_an_index_of_another_pool_or_other_settings_is_never_used(pool_copy, g1_store,
                                                                  tmp_path, caplog):
    import json

    root = pool_copy.path / "indexes"
    Recall(IVF).build(pool_copy, index_dir=root)
    other = RecallConfig(**{**IVF.to_dict(), "nlist": 4})
    Recall(other).build(pool_copy, index_dir=root)
    assert len(list(root.glob("pose-*"))) == 2  # one set per settings; nprobe is not one
    nprobe = RecallConfig(**{**IVF.to_dict(), "nprobe": 2})
    assert Recall(nprobe).build(pool_copy, index_dir=root).index_status == "loaded"
    # the pool's set copied in under the name another store's set would have
    target = Recall(IVF).build(g1_store)
    key = settings_key(index_settings(g1_store, target.indexed, IVF, None))
    src = sorted(root.glob("pose-*"))[0]
    shutil.copytree(src, find_set(tmp_path / "elsewhere", key))
    # and a set whose index.json was edited to claim this pool's settings
    d = find_set(tmp_path / "edited", key)
    shutil.copytree(src, d)
    info = json.loads((d / "index.json").read_text())
    info["key"] = key
    (d / "index.json").write_text(json.dumps(info))
    for where in ("elsewhere", "edited"):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="simdex.cascade.recall"):
            got = Recall(IVF).build(g1_store, index_dir=tmp_path / where)
        assert got.index_status == "built" and "built for other inputs" in caplog.text
        np.testing.assert_array_equal(search(got, pool_copy), search(target, pool_copy))


def test_mine_keeps_the_index_beside_the_pool_and_says_how_it_got_it(pool_copy, g1_store,
                                                                     tmp_path):
    from simdex.cascade.mine import MineConfig, mine

    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=40,
                     recall=RecallConfig(recall_k=100))
    a = mine(g1_store, pool_copy, tmp_path / "a", cfg)
    b = mine(g1_store, pool_copy, tmp_path / "b", cfg)
    c = mine(g1_store, pool_copy, tmp_path / "c", cfg, index_dir=None)
    assert (a["index_status"], b["index_status"], c["index_status"]) == (
        "built", "loaded", "memory")
    assert (pool_copy.path / "indexes").is_dir()
    [saved] = pool_copy.summary()["indexes"]  # simdex pool info lists it
    assert saved["parts"] == {"both": "flat", "left": "flat", "right": "flat"}
    assert saved["bytes"] > 0
    for name in ("candidates.parquet", "mined.parquet"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes() \
            == (tmp_path / "c" / name).read_bytes()


def test_extending_into_files_equals_extending_in_memory(tmp_path):
    """The streamed extension (pool add) lays out exactly what the in-memory one does, from an
    old index read through memory-mapped files."""
    from simdex.cascade import index_cache as ic
    from simdex.cascade.pose_index import PoseIndex

    rng = np.random.default_rng(0)
    v = rng.normal(size=(3000, 6)).astype(np.float32)
    cent = PoseIndex.train(v[:1000], nlist=7, seed=0)
    old = PoseIndex(6, cent, "float16").add(np.arange(2000), v[:2000])
    ic.save({"both": old}, tmp_path / "set", {"k": 1}, ic.settings_key({"k": 1}))
    mapped = ic.load(tmp_path / "set", ic.settings_key({"k": 1}))["both"]
    assert isinstance(mapped.packed, np.memmap)
    new_ids, new_v = np.arange(2000, 3000), v[2000:]
    mem = ic.extend(mapped, new_ids, new_v)
    (tmp_path / "out").mkdir()
    disk = ic.extend(mapped, new_ids, new_v, tmp_path / "out", "both")
    assert isinstance(disk.packed, np.memmap)
    for what in ("ids", "packed", "offsets"):
        np.testing.assert_array_equal(getattr(disk, what), getattr(mem, what))
    assert disk.ntotal == 3000 and np.all(np.diff(disk.offsets) >= np.diff(old.offsets))
    q = rng.normal(size=(5, 6)).astype(np.float32)
    for a, b in zip(disk.search(q, 50, 3), mem.search(q, 50, 3), strict=True):
        np.testing.assert_array_equal(a, b)
