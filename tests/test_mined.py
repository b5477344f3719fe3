"""What gets mined (issue 16): idle windows, hub samples, a Stage III that keeps what it cannot
verify in place, and videos that do not fit their episode."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from test_lerobot import CAM, copy_v21

from simdex.cascade.hubs import cap_hubs, hub_cap, hubness
from simdex.cascade.idle import IDLE_THRESHOLDS, is_idle
from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.recall import RecallConfig
from simdex.cascade.run import Run
from simdex.errors import SimdexError
from simdex.layout import HORIZON, delta_slice, tips_slice
from simdex.robot import RobotStore
from simdex.store import window_motion


def test_window_motion_is_the_mean_speed_of_the_window(real_pool):
    p = real_pool
    m = np.asarray(p.motion)
    assert m.shape == (p.n_samples, 3) and (m >= 0).all()
    assert np.array_equal(m, window_motion(p.action, p.sample_start, p.sample_valid))
    s = int(np.flatnonzero(np.asarray(p.sample_valid) == 3)[5])
    a = np.asarray(p.action[p.sample_start[s]:p.sample_start[s] + HORIZON + 1], np.float64)
    want = np.zeros(3)
    for h in range(2):
        d = a[:HORIZON, delta_slice(h)]
        tips = a[:, tips_slice(h)].reshape(-1, 5, 3)
        tip = np.linalg.norm(tips[1:] - tips[:-1], axis=2).mean(axis=1)
        v = np.array([np.linalg.norm(d[:, :3], axis=1).mean(), np.linalg.norm(d[:, 3:], axis=1)
                      .mean(), tip.mean()]) * 30
        want = np.maximum(want, v)
    np.testing.assert_allclose(m[s], want, rtol=2e-3, atol=1e-6)
    assert (p.path / "samples" / "motion.npy").exists()  # written at build, not recomputed


def test_idle_thresholds_and_keep_idle(g1_store, real_pool, tmp_path):
    idle = is_idle(g1_store.motion)
    assert 0.02 < idle.mean() < 0.2 and is_idle(np.zeros((1, 3)))[0]
    assert not is_idle(np.array([[0.02, 0.0, 0.0]]))[0]  # one energy above is enough to move
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=60, per_anchor=3,
                     recall=RecallConfig(recall_k=200))
    kept = mine(g1_store, real_pool, tmp_path / "keep",
                MineConfig(**{**cfg.__dict__, "keep_idle": True}))
    default = mine(g1_store, real_pool, tmp_path / "default", cfg)
    assert kept["counts"]["anchors"] == default["idle"]["anchors_total"]
    assert default["counts"]["anchors"] == kept["counts"]["anchors"] - default["idle"][
        "idle_anchors"]
    assert kept["counts"]["pool_indexed"] - default["counts"]["pool_indexed"] == int(
        (is_idle(real_pool.motion) & (np.asarray(real_pool.sample_valid) > 0)).sum())
    with pytest.raises(SimdexError, match="idle_thresholds"):
        MineConfig(idle_thresholds=(0.1, 0.1))
    every = MineConfig(**{**cfg.__dict__, "idle_thresholds": (9.0, 90.0, 9.0)})
    with pytest.raises(SimdexError, match="every anchor is idle"):
        mine(g1_store, real_pool, tmp_path / "all_idle", every)
    assert IDLE_THRESHOLDS == tuple(MineConfig().idle_thresholds)


def test_cap_hubs_refills_from_the_next_candidates():
    # 6 anchors, each list: sample 100 first, then its own samples
    anchor = np.repeat(np.arange(6), 4)
    sample = np.array([[100, 10 * a + 1, 10 * a + 2, 10 * a + 3] for a in range(6)]).ravel()
    rank = np.tile(np.arange(1, 5), 6)
    chosen = cap_hubs(anchor, sample, rank, per_anchor=2, cap=2)
    per = chosen.reshape(6, 4)
    assert per[:2].tolist() == [[True, True, False, False]] * 2  # the first two keep the hub
    assert per[2:].tolist() == [[False, True, True, False]] * 4  # the rest refill
    assert (per.sum(axis=1) == 2).all()
    assert cap_hubs(anchor, sample, rank, 2, None).reshape(6, 4)[:, :2].all()
    h = hubness(sample[chosen], n_items=30, n_anchors=6)
    before = hubness(sample[rank <= 2], n_items=30, n_anchors=6)
    assert before["max_share"] == 1.0 and before["top_sample"] == 100
    assert h["max_share"] == pytest.approx(2 / 6) and h["skewness"] < before["skewness"]
    assert hub_cap(0.05, 100) == 10 and hub_cap(0.05, 1000) == 50 and hub_cap(None, 5) is None


def test_the_g1_run_caps_hubs_and_records_them(g1_store, real_pool, tmp_path):
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=20, per_anchor=5,
                     recall=RecallConfig(recall_k=300))
    info = mine(g1_store, real_pool, tmp_path / "run", cfg)
    h = info["hubness"]
    n = info["counts"]["anchors"]
    assert h["cap"] == max(10, int(np.ceil(0.05 * n)))
    assert h["before"]["max_share"] > 0.2  # the bundled pool has strong hubs
    assert h["after"]["max_share"] < h["before"]["max_share"]
    assert h["after"]["max_share"] <= h["cap"] / n + 1e-9
    run = Run.open(tmp_path / "run")
    c = run.candidates.to_pylist()
    mined_rows = [r for r in c if r["stage"] == "rank" and r["mined"]]
    per_anchor = {}
    for r in mined_rows:
        per_anchor.setdefault((r["anchor_episode"], r["anchor_frame"]), []).append(r)
    assert max(len(v) for v in per_anchor.values()) <= 5
    served = {}
    for r in mined_rows:
        served[(r["episode"], r["start_frame"])] = served.get((r["episode"], r["start_frame"]),
                                                              0) + 1
    assert max(served.values()) <= h["cap"]
    assert len(served) == run.mined.num_rows  # the mined subset is exactly the flagged rows


def test_the_pool_share_cap_keeps_the_best_ranked_samples(g1_store, real_pool, tmp_path):
    base = dict(stages=("recall", "rank"), anchor_stride=20, per_anchor=5,
                recall=RecallConfig(recall_k=300))
    free = mine(g1_store, real_pool, tmp_path / "free", MineConfig(**base, max_pool_share=None))
    capped = mine(g1_store, real_pool, tmp_path / "capped", MineConfig(**base))
    n_pool = real_pool.n_samples
    cap = int(0.05 * n_pool)
    assert free["subset"]["cap"] is None and free["subset"]["kept"] == free["counts"]["mined"]
    assert free["counts"]["mined"] > cap  # the bundled pool's lists unite to more than 5 %
    sub = capped["subset"]
    assert sub["cap"] == cap and sub["united"] == free["counts"]["mined"]
    assert capped["counts"]["mined"] == sub["kept"] == cap
    assert sub["pool_share"] == pytest.approx(cap / n_pool)
    fm, cm = Run.open(tmp_path / "free").mined, Run.open(tmp_path / "capped").mined
    # the cap keeps a prefix of the uncapped subset's order: best rank, then Σ 1/rank
    assert cm.column("sample").to_pylist() == fm.column("sample").to_pylist()[:cap]
    assert cm.column("score").to_pylist() == fm.column("score").to_pylist()[:cap]
    # candidates.parquet flags exactly the kept samples' rows; the rest keep their ranks
    rows = [r for r in Run.open(tmp_path / "capped").candidates.to_pylist()
            if r["stage"] == "rank"]
    flagged = {(r["episode"], r["start_frame"]) for r in rows if r["mined"]}
    kept = set(zip(cm.column("episode").to_pylist(), cm.column("start_frame").to_pylist(),
                   strict=True))
    assert flagged == kept
    free_rows = [r for r in Run.open(tmp_path / "free").candidates.to_pylist()
                 if r["stage"] == "rank"]
    assert len(rows) == len(free_rows)
    assert capped["hubness"]["after"]["max_share"] <= free["hubness"]["after"]["max_share"]
    # a budget below the share wins; bad values are refused
    assert MineConfig(budget=7).subset_cap(n_pool) == 7
    assert MineConfig(budget=10**6).subset_cap(n_pool) == cap
    assert MineConfig(max_pool_share=None).subset_cap(n_pool) is None
    for bad in (0, 1.5, -0.1):
        with pytest.raises(SimdexError, match="max_pool_share"):
            MineConfig(max_pool_share=bad)


def test_video_that_does_not_fit_its_episode_is_flagged(tmp_path):
    import cv2

    ds = copy_v21(tmp_path / "ds", [1, 2])
    video = ds / "videos" / "chunk-000" / CAM / "episode_000001.mp4"
    frames = []
    cap = cv2.VideoCapture(str(video))
    for _ in range(5):
        ok, f = cap.read()
        frames.append(f)
    cap.release()
    h, w = frames[0].shape[:2]
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    for f in frames:
        wr.write(f)
    wr.release()
    (ds / "videos" / "chunk-000" / CAM / "episode_000002.mp4").write_bytes(b"not a video")
    store = RobotStore.import_dataset(ds, "g1_inspire", tmp_path / "robot", workers=1)
    assert store.n_episodes == 2 and not store.column("has_video").any()
    reasons = store.errors.column("reason").to_pylist()
    assert any("video has 5 frames" in r and "kept without video" in r for r in reasons)
    assert any("cannot be read" in r for r in reasons)
    assert len(reasons) == 2  # once per file


def test_flow_cache_stats_in_run_json(g1_store, real_pool, tmp_path):
    cfg = MineConfig(anchor_stride=120, per_anchor=3, rerank_k=10,
                     recall=RecallConfig(recall_k=200))
    out = tmp_path / "run"
    info = mine(g1_store, real_pool, out, cfg)
    fc = info["flow_cache"]
    assert fc["windows"] > 0 and fc["computed"] == fc["windows"] and fc["hit_rate"] == 0
    for f in ("run.json", "mined.parquet", "candidates.parquet"):
        (out / f).unlink()
    again = mine(g1_store, real_pool, out, cfg)["flow_cache"]
    assert again["computed"] == 0 and again["hit_rate"] == 1.0
    # Stage III never moves what it cannot verify: unscored rows keep their Stage II rank
    c = Run.open(out).candidates.to_pylist()
    by = {}
    for r in c:
        by.setdefault((r["anchor_episode"], r["anchor_frame"], r["episode"], r["start_frame"]),
                      {})[r["stage"]] = r
    rows = [v for v in by.values() if "rerank" in v]
    assert rows and all(v["rerank"]["rank"] == v["rank"]["rank"] for v in rows
                        if v["rerank"]["no_video"])
    json.dumps(info)  # every figure in run.json is plain JSON


def test_report_shows_the_mined_list_and_every_anchor(g1_store, real_pool, tmp_path):
    from simdex.report.page import write_report

    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=60, per_anchor=3,
                     recall=RecallConfig(recall_k=200))
    mine(g1_store, real_pool, tmp_path / "run", cfg)
    html = write_report(tmp_path / "run", tmp_path / "rep").read_text()
    n = Run.open(tmp_path / "run").info["counts"]["anchors"]
    assert f"All anchors ({n:,}) by robot episode" in html
    assert "What was mined for this anchor" in html and "frames" in html
    assert "idle anchors" in html and "hubs (top 3 lists)" in html
    assert 'href="../run/mined.parquet"' in html
    assert "<pre>" not in html.split("Config")[1].split("</table>")[0]  # config as a table
    shutil.rmtree(tmp_path / "rep")
