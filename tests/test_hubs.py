"""Hub-free rankings (issue 43): the hub corrections of Stage II, the stillness-free component
distances, episode-start windows, and the hubness record in ``run.json``."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from simdex.cascade.hubs import hub_pass
from simdex.cascade.idle import episode_start, settle_frames
from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.ranking import HubScale, component_distances, motion_features
from simdex.cascade.recall import RecallConfig
from simdex.cascade.run import Run
from simdex.errors import SimdexError


def _pairs():
    """Sample 7 sits at distance 1.0 from all 20 anchors (a hub); sample 3 at 0.2 from anchor
    0 and 2.0 from the rest; every component alike."""
    s, d = [], []
    for a in range(20):
        s += [7, 3]
        d += [1.0, 0.2 if a == 0 else 2.0]
    return np.array(s), np.repeat(np.array(d)[:, None], 4, axis=1)


@pytest.mark.parametrize("method", ["csls", "mp"])
def test_a_hub_loses_the_anchors_it_is_not_specially_close_to(method):
    s, d = _pairs()
    hub = HubScale.fit(s, d, method, k=5)
    ids = np.array([7, 3])
    # anchor 0: sample 3 is nearer than the hub even before the correction
    plain0, plain1 = d[[0, 1]].T, d[[2, 3]].T
    fixed0, fixed1 = hub.correct(ids, plain0), hub.correct(ids, plain1)
    assert (fixed0[:, 1] < fixed0[:, 0]).all()
    # anchor 1: the hub stays nearer, but by less than its raw margin (it is close to all)
    assert (fixed1[:, 0] < fixed1[:, 1]).all()
    if method == "csls":
        # r(7) = 1.0 (its 5 nearest anchors), r(3) = (0.2 + 4 · 2.0) / 5
        r3 = (0.2 + 4 * 2.0) / 5
        np.testing.assert_allclose(fixed1[0], [2 * 1.0 - 1.0, 2 * 2.0 - r3])
    else:
        mu3 = (0.2 + 19 * 2.0) / 20
        assert fixed1[1, 1] == pytest.approx((2.0 - mu3) / hub.spread[0, 1])
    # +inf (a hand the candidate lacks) stays +inf; an unknown sample gets the fallback
    out = hub.correct(np.array([7, 99]), np.array([[np.inf, 1.0]] * 4))
    assert np.isinf(out[:, 0]).all() and np.isfinite(out[:, 1]).all()


def test_hub_scale_saves_and_loads(tmp_path):
    s, d = _pairs()
    hub = HubScale.fit(s, d, "mp", k=5)
    hub.save(tmp_path / "hub.npz")
    back = HubScale.load(tmp_path / "hub.npz")
    ids, dist = np.array([3, 7, 5]), np.arange(12.0).reshape(4, 3)
    assert np.array_equal(back.correct(ids, dist), hub.correct(ids, dist))
    with pytest.raises(ValueError, match="hub method"):
        HubScale.fit(s, d, "zscore", k=5)


def test_too_few_anchors_fall_back_with_a_warning(tmp_path, caplog):
    cfg = MineConfig(hub="csls", hub_k=50)

    def stage12(ids):
        raise AssertionError("the fallback measures nothing")

    with caplog.at_level(logging.WARNING):
        assert hub_pass(np.arange(20), cfg, stage12, np.zeros(5, np.int64), 1000, tmp_path) is None
    lines = [r.getMessage() for r in caplog.records if "hub correction" in r.getMessage()]
    assert len(lines) == 1 and "\n" not in lines[0] and "hub_k=50" in lines[0]
    assert (tmp_path / "hub.json").exists() and not (tmp_path / "hub.npz").exists()
    with pytest.raises(SimdexError, match="hub must be one of"):
        MineConfig(hub="bogus")


def test_relative_distances_put_a_still_window_at_the_far_end(real_pool):
    p = real_pool
    s = np.flatnonzero(np.asarray(p.sample_valid) == 3)[:40]
    f = motion_features(p, s)
    still = motion_features(p, s[:1])
    still.flat[:] = 0.0  # no motion, no fingers: the origin of every component
    d = component_distances(f, 5, still, relative=True)
    np.testing.assert_allclose(d, 2.0, rtol=1e-5)  # ‖a‖ / (‖a‖ + 0) on each of two hands
    rel = component_distances(f, 5, f, relative=True)
    raw = component_distances(f, 5, f)
    assert (rel >= 0).all() and (rel <= 2 + 1e-9).all() and rel[:, 5].max() == 0
    assert not np.allclose(np.argsort(rel[0]), np.argsort(raw[0]))


def test_finger_motion_is_the_trajectory_less_its_first_frame(real_pool):
    from simdex.cascade.ranking import BOUNDS, SIZES

    p = real_pool
    s = np.flatnonzero(np.asarray(p.sample_valid) == 3)[:40]
    fg = slice(BOUNDS[2], BOUNDS[2] + SIZES[2])
    for rate in (1.0, 1.5):
        grip = motion_features(p, s, time_scale=rate).flat[..., fg].reshape(40, 2, 30, 15)
        move = motion_features(p, s, time_scale=rate, finger_motion=True)
        m = move.flat[..., fg].reshape(40, 2, 30, 15)
        np.testing.assert_allclose(m, grip - grip[:, :, :1], atol=1e-6)
        assert (m[:, :, 0] == 0).all() and np.abs(m).max() > 0.01  # the fingers do move
        # the other components are untouched
        other = motion_features(p, s, time_scale=rate).flat
        assert np.array_equal(np.delete(move.flat, np.r_[fg], axis=-1),
                              np.delete(other, np.r_[fg], axis=-1))


def test_a_run_recorded_before_a_setting_existed_is_still_reused(tmp_path, g1_store, real_pool,
                                                                 monkeypatch):
    """``finger_motion`` (and any later setting) absent from an older ``run.json`` reads as its
    default: the run is not mined again."""
    import json

    cfg = MineConfig(stages=("recall",), anchor_stride=400, align=False,
                     recall=RecallConfig(use_language=False))
    to_dict = MineConfig.to_dict
    with monkeypatch.context() as m:  # a run made (and sealed) before the setting existed
        m.setattr(MineConfig, "to_dict",
                  lambda self: {k: v for k, v in to_dict(self).items() if k != "finger_motion"})
        mine(g1_store, real_pool, tmp_path / "run", cfg)
    f = tmp_path / "run" / "run.json"
    assert "finger_motion" not in json.loads(f.read_text())["config"]
    before = f.stat().st_mtime_ns
    mine(g1_store, real_pool, tmp_path / "run", cfg)
    assert f.stat().st_mtime_ns == before  # reused, not written again
    from dataclasses import replace

    again = mine(g1_store, real_pool, tmp_path / "run", replace(cfg, finger_motion=True))
    assert again["config"]["finger_motion"] is True  # a real change of setting still counts


def test_episode_start_windows_come_from_the_data(real_pool):
    p = real_pool
    settle = settle_frames(p)
    nf = p.column("n_frames")
    assert settle.shape == (p.n_episodes,) and (settle < np.maximum(nf // 2, 1)).all()
    assert (settle > 0).sum() >= 5  # most bundled episodes start with hands still coming in
    start = episode_start(p)
    frame = p.sample_frame(np.arange(p.n_samples))
    ep = np.asarray(p.sample_episode)
    assert np.array_equal(start, frame < settle[ep])
    assert 0 < start.mean() < 0.3
    assert len(set(settle[settle > 0].tolist())) > 3  # not one fixed frame count
    cfg = MineConfig(skip_episode_starts=True)
    from simdex.cascade.mine import pool_include

    assert not (pool_include(p, cfg) & start).any()


@pytest.fixture(scope="module")
def hub_runs(tmp_path_factory, g1_store, real_pool):
    """A small real G1 run (every 120th frame, motion only) with and without the correction."""
    base = tmp_path_factory.mktemp("hubs")
    cfg = MineConfig(stages=("recall", "rank"), anchor_stride=120, align=False,
                     recall=RecallConfig(use_language=False), max_anchor_share=None)
    runs = {}
    for name, kw in (("none", {}), ("mp", {"hub": "mp"}), ("mp2", {"hub": "mp"}),
                     ("rel", {"relative_distances": True})):
        from dataclasses import replace

        runs[name] = (mine(g1_store, real_pool, base / name, replace(cfg, **kw)), base / name)
    return runs


def test_run_json_records_the_lists_hubness_before_and_after(hub_runs):
    info, out = hub_runs["mp"]
    h = info["hubness"]
    c = h["correction"]
    assert c["method"] == "mp" and not c["fallback"] and c["probe_anchors"] == (
        info["counts"]["anchors"])
    for key in ("max_share", "skewness", "top_sample"):
        assert key in c["uncorrected"] and key in h["before"]
    # the uncorrected lists are the plain run's lists
    plain = hub_runs["none"][0]["hubness"]
    assert c["uncorrected"]["max_share"] == pytest.approx(plain["before"]["max_share"])
    assert c["uncorrected"]["top_sample"] == plain["before"]["top_sample"]
    assert "correction" not in plain
    assert h["before"]["max_share"] < plain["before"]["max_share"]  # the hub is spread out
    assert Run.open(out).candidates.num_rows == Run.open(hub_runs["none"][1]).candidates.num_rows


def test_the_corrected_run_is_deterministic(hub_runs):
    a, b = hub_runs["mp"][1], hub_runs["mp2"][1]
    for name in ("candidates.parquet", "mined.parquet"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    rel = Run.open(hub_runs["rel"][1]).candidates.column("start_frame")
    plain = Run.open(hub_runs["none"][1]).candidates.column("start_frame")
    assert rel.to_pylist() != plain.to_pylist()


def test_the_report_shows_the_correction(hub_runs):
    from types import SimpleNamespace

    from simdex.report.page import _cascade_facts

    facts = _cascade_facts(SimpleNamespace(run=Run.open(hub_runs["mp"][1])))
    u = hub_runs["mp"][0]["hubness"]["correction"]["uncorrected"]
    assert "hub correction" in facts and "mp (k 10" in facts
    assert f"{u['max_share']:.1%}" in facts
    assert "hub correction" not in _cascade_facts(SimpleNamespace(run=Run.open(
        hub_runs["none"][1])))
