"""``simdex bench shard`` on a tiny pool: every figure measured, positive and consistent."""

from __future__ import annotations

import pytest

from simdex.bench.shard import bench_shard, markdown, sizing
from simdex.store import Store
from simdex.synth import SynthConfig, synth_pool


def test_bench_shard_tiny(tmp_path):
    # the pool's own samples as anchors (bench_shard reuses the pool written here)
    robot = Store.open(synth_pool(tmp_path / "pool", 3000, SynthConfig(seed=0), workers=1).path)
    r = bench_shard(tmp_path, samples=3000, robot=robot, nlists=(8, 16), probe_nlists=(64,),
                    batches=(48, 16), merge_shards=(3, 5), k=40, nprobe=4, workers=1,
                    merge_anchors=4)
    assert r["samples"] == 3000 and r["store_bytes"] > 0
    assert r["anchors"]["n"] == 48
    assert r["anchors"]["bimanual"] + r["anchors"]["one_hand"] == 48
    flat, ivf8, ivf16 = r["runs"]
    assert flat["kind"] == "flat" and ivf8["nlist"] == 8 and ivf16["nlist"] == 16
    members = r["members"]
    assert 0 < members["both"] <= members["left"] <= r["language"]["indexed"] <= 3000
    for run in r["runs"]:
        assert run["build_s"] > 0 and all(v > 0 for v in run["search_s"].values())
        assert set(run["search_s"]) == {"48", "16"}
        # float16 codes: 2 bytes per dimension of every member of the three indexes
        assert run["vectors"] == 2 * (30 * members["both"] + 15 * members["left"]
                                      + 15 * members["right"])
        assert run["members"] == members
        assert run["peak_bytes"] >= run["rss_bytes"]  # the peak is at least the end
    assert flat["centroids"] == 0 and ivf16["centroids"] == 4 * 16 * (30 + 15 + 15)
    assert ivf8["train_s"] > 0 and ivf8["probe_s"] > 0
    s2 = r["stage2"]
    assert s2["anchors"] == 16 and 0 < s2["unique"] <= s2["pairs"] <= 16 * 40 and s2["s"] > 0
    assert r["language"]["array_bytes"] > 0 and r["language"]["s"] > 0
    assert set(r["merge_s"]) == {"3", "5"} and all(v > 0 for v in r["merge_s"].values())
    assert set(r["probe_s"]) == {"64"}

    z = sizing(r, 1e9)
    assert z["shards"] == 125
    assert z["search_per_anchor_s"] > z["probe_per_anchor_s"] > 0
    assert z["store_bytes"] == pytest.approx(r["store_bytes"] / 3000 * 1e9)
    text = markdown(r)
    assert "| store on disk |" in text and "Stage II distances" in text and "| 10B |" in text
