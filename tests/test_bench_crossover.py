"""The crossover benchmark at toy size: every method timed at every pool size."""

from __future__ import annotations

from simdex.bench.crossover import CASCADE, DTW, EXHAUSTIVE, bench_crossover, markdown


def test_crossover_times_every_method_at_every_size(tmp_path, g1_store):
    sizes = [2000, 5000]
    res = bench_crossover(tmp_path, sizes, anchors=3, robot=g1_store, dtw_anchors=2,
                          dtw_subset_from=5000)
    methods = [c[0] for c in CASCADE] + [EXHAUSTIVE, DTW]
    cells = {(r["samples"], r["method"]): r for r in res["rows"]}
    assert set(cells) == {(n, m) for n in sizes for m in methods}
    assert all(r["wall_s"] > 0 and r["ratio"] > 0 and r["cpu_s"] > 0 for r in res["rows"])
    # the first runs built the pose index, the second ones loaded it
    for n in sizes:
        assert [cells[(n, c[0])]["index_status"] for c in CASCADE] == [
            "built", "loaded", "built", "loaded"]
        assert res["fastest"][n] in methods
    # DTW on 2 anchors, scaled, only from 5,000 samples up
    assert cells[(2000, DTW)]["measured_anchors"] == res["anchors"]
    assert cells[(5000, DTW)]["measured_anchors"] == 2 < res["anchors"]
    assert 0 < cells[(5000, DTW)]["dtw_fixed_s"] < cells[(5000, DTW)]["wall_s"]
    assert (tmp_path / "pool-5000" / "indexes").is_dir()
    text = markdown(res)
    assert all(m in text for m in methods) and "5,000 samples" in text
