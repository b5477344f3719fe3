"""``simdex bench cotrain`` (the haystack design, issue 41): world, streams, statistics, the
final store's phase, the old work directory, and kill-and-resume of a reduced quick run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace

import numpy as np
import pytest

from simdex.bench import cotrain_design as cd
from simdex.bench import cotrain_saving as cs
from simdex.errors import SimdexError

TINY = replace(cs.SavingConfig(), profile="test", base_episodes=2, scales=(0.5, 1.0),
               draws_small=2, draws_large=1, pool_samples=10_000, target_share=0.05,
               test_episodes=1, ratios=(1.0,), proportional=False, recall_k=100,
               max_steps=10, patience=1, val_every=5, d_model=16, d_ff=32, n_layers=1,
               eval_samples=8, k_samples=2, g1=False, phase="dev", rq2_high=1.0, workers=1)
"""The quick profile reduced to seconds: 2 draws at 0.5x and 1 at 1x, 18 cells of 10 steps, on
one worker (the suite already runs two; `test_bench_quality` runs the shared `_map` on two)."""

SCRIPT = """
import json, sys
from simdex.bench import cotrain_saving as cs
if __name__ == "__main__":
    cs.run_benchmark(sys.argv[1], cs._config(json.loads(open(sys.argv[2]).read())))
"""


# -- world and streams ------------------------------------------------------------------------
def test_haystack_weights_name_the_confusers_and_sum_to_one():
    from simdex.synth.skills import CONFUSER_OF, LIBRARY, SKILLS

    w = cd.haystack_weights(0.01, 0.04)
    assert abs(sum(w.values()) - 1) < 1e-12
    assert all(w[t] == 0.01 for t in cd.TARGETS) and set(CONFUSER_OF.values()) == set(cd.TARGETS)
    assert set(w) == set(LIBRARY) and len(SKILLS) == 14  # the default pools keep 14 skills
    with pytest.raises(SimdexError, match="no share"):
        cd.haystack_weights(0.2, 0.2)


def test_synth_config_weights_are_checked_and_absent_from_old_settings():
    from simdex.synth import SynthConfig

    with pytest.raises(SimdexError, match="weights"):
        SynthConfig(skills=("flick", "tap"), weights=(1.0,)).skill_names()
    assert SynthConfig(skills=("flick", "tap"), weights=(1, 3)).probabilities().tolist() == [
        0.25, 0.75]
    # an unweighted config keeps its settings as before (no weights key: old pools' keys hold)
    assert "weights" not in SynthConfig().to_dict()


def test_streams_keep_counts_skills_and_the_eligible_windows():
    skill = np.array(["a", "b", "a", "b", "a", "b"])
    sample = np.array([5, 7, 5, 9, 11, 7])
    got, sk = cd.mined_stream((skill, sample, np.zeros(6)), 3)
    assert got.tolist() == [5, 7, 9] and sk.tolist() == ["a", "b", "b"]  # first places kept
    ok = np.zeros(100, bool)
    ok[::2] = True
    r = cd.random_stream(ok, 20, 0)
    assert len(set(r.tolist())) == 20 and ok[r].all()
    with pytest.raises(SimdexError, match="eligible"):
        cd.random_stream(ok, 51, 0)


# -- statistics -------------------------------------------------------------------------------
def test_saving_interpolates_in_log_scale_and_efficiency_reads_against_ideal():
    scales = [0.25, 0.5, 1.0, 2.0, 4.0]
    # robot only falls by 0.1 per doubling; an arm at 0.5x with robot only's 2x error saves 4x
    curve = {s: {d: 1.0 - 0.1 * np.log2(s / 0.25) + 0.001 * d for d in range(6)}
             for s in scales}
    arms = {"+ ideal": {d: curve[2.0][d] for d in range(6)},
            "+ mined": {d: curve[1.0][d] for d in range(6)},
            "+ random": {d: curve[0.5][d] for d in range(6)}}
    sav = cd.savings(curve, arms, at=0.5, n_boot=200)
    assert abs(sav["+ ideal"]["S"] - 4.0) < 1e-6 and abs(sav["+ mined"]["S"] - 2.0) < 1e-6
    assert abs(sav["+ mined"]["efficiency"] - 1 / 3) < 1e-6
    assert sav["+ random"]["efficiency"] == pytest.approx(0.0, abs=1e-6)
    assert sav["+ ideal"]["lo"] <= 4.0 <= sav["+ ideal"]["hi"]
    never = cd.savings(curve, {"+ ideal": {d: 0.1 for d in range(6)}}, at=0.5, n_boot=50)
    assert never["+ ideal"]["S"] == float("inf")  # better than robot only at the top scale


def test_paired_gain_and_declared_contrast():
    base = {d: 1.0 for d in range(10)}
    other = {d: 0.9 + 0.01 * (d % 2) for d in range(10)}
    g = cd.paired(base, other)
    assert g["n"] == 10 and g["lower"] == 10 and g["lo"] < g["mean"] < g["hi"]
    assert g["mean"] == pytest.approx(0.095)
    gains = {0.5: {d: 0.2 + 0.01 * (d % 3) for d in range(30)},
             2.0: {d: 0.05 + 0.01 * (d % 2) for d in range(10)}}
    c = cd.contrast(gains, 0.5, 2.0)
    assert c["n"] == [30, 10] and c["lo"] > 0 and c["diff"] == pytest.approx(
        np.mean(list(gains[0.5].values())) - np.mean(list(gains[2.0].values())))


def test_intervals_over_test_episodes_widen_where_the_episodes_disagree():
    # every draw alike, so the draws alone give a zero-width interval; the test episodes
    # disagree (resample i moves + mined by noise i), which only the two-way interval sees
    scales, nb = [0.25, 0.5, 1.0, 2.0, 4.0], 400
    noise = np.random.default_rng(0).normal(0, 0.03, nb)
    curve = {s: {d: 1.0 - 0.1 * np.log2(s / 0.25) for d in range(6)} for s in scales}
    arms = {"+ ideal": {d: curve[2.0][0] for d in range(6)},
            "+ mined": {d: curve[1.0][0] for d in range(6)}}

    def rep(v: dict) -> dict:
        return {d: np.full(nb, x) for d, x in v.items()}

    r_arms = {"+ ideal": rep(arms["+ ideal"]),
              "+ mined": {d: curve[1.0][0] + noise for d in range(6)}}
    sav = cd.savings(curve, arms, at=0.5, n_boot=nb,
                     reps=({s: rep(v) for s, v in curve.items()}, r_arms))
    m = sav["+ mined"]
    assert m["lo_draws"] == pytest.approx(2.0) and m["hi_draws"] == pytest.approx(2.0)
    assert m["lo"] < 1.9 and m["hi"] > 2.1 and m["resamples"] == "draws and test episodes"
    assert sav["+ ideal"]["lo"] == pytest.approx(4.0)  # its episodes agree: no widening
    base = {d: np.ones(nb) for d in range(10)}
    lo, hi = cd.paired_boot(base, {d: 0.9 + noise for d in range(10)})
    assert lo < 0.1 - 0.03 and hi > 0.1 + 0.03  # t over the draws alone: exactly 0.1
    gains = {0.5: {d: 0.2 + noise for d in range(30)}, 2.0: {d: np.full(nb, 0.05)
                                                             for d in range(10)}}
    lo, hi = cd.contrast_boot(gains, 0.5, 2.0)
    assert lo < 0.15 < hi and hi - lo > 0.08
    w = cd.episode_weights(7, 50, seed=3)
    assert w.shape == (50, 7) and np.all(w.sum(1) == 7) and (w == 0).any()
    assert np.array_equal(w, cd.episode_weights(7, 50, seed=3))


def test_final_store_opens_only_in_the_final_phase(tmp_path):
    with pytest.raises(SimdexError, match="only in the final phase"):
        cd.open_test_store(tmp_path / "x", "final", "dev")
    with pytest.raises(SimdexError, match="phase"):
        cd.open_test_store(tmp_path / "x", "dev", "select")


def test_old_design_work_directory_is_refused_by_name(tmp_path):
    from simdex.cli import main

    old = tmp_path / "old"
    (old / "runs" / "random_1").mkdir(parents=True)
    (old / "results.json").write_text(json.dumps({"cells": [], "flywheel": None}))
    with pytest.raises(SimdexError, match="earlier cotrain design"):
        cs.check_work(old)
    assert main(["bench", "cotrain", "--quick", "--work", str(old), "--no-write"]) == 2
    assert not (old / "design.json").exists()


def test_metric_trajectory_composes_deltas_in_the_moving_frame():
    from simdex.bench.cotrain_metric import trajectory

    chunk = np.zeros((1, 30, 42))
    chunk[0, :, 0] = 0.01                  # left wrist: 1 cm forward per step ...
    chunk[0, :, 5] = np.pi / 2 / 30        # ... turning a quarter circle about z over the chunk
    p = trajectory(chunk)[0, 0]
    assert np.linalg.norm(p[-1]) < 0.3 and p[-1, 1] > 0.1  # a quarter arc, not a straight line
    assert np.allclose(trajectory(np.zeros((2, 30, 42))), 0)


# -- the reduced quick run: dev phase killed mid-grid and resumed; then the final phase -------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    w = tmp_path_factory.mktemp("cotrain_saving") / "work"
    script, cfg_file = w.parent / "run.py", w.parent / "cfg.json"
    script.write_text(SCRIPT)
    cfg_file.write_text(json.dumps(asdict(TINY)))
    proc = subprocess.Popen([sys.executable, str(script), str(w), str(cfg_file)],
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and len(
            list((w / "cells").glob("*.json"))) < 3:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {p.name: p.read_bytes() for p in (w / "cells").glob("*.json")}
    # a model may be trained and not yet scored when the kill came: it is not trained again
    trained_before = len(list((w / "models").glob("*/cell_train.json")))
    res = cs.run_benchmark(w, TINY)
    return w, before, res, trained_before


def test_a_killed_run_resumes_without_retraining_finished_cells(tiny):
    w, before, res, trained_before = tiny
    # 0.5x: robot only, 3 arms at the fixed budget, 3 at each sweep ratio; 1x: robot only, 3
    n = TINY.draws_small * (1 + 3 + 3 * len(TINY.ratios)) + TINY.draws_large * 4
    assert 3 <= len(before) < n, "the run was not killed mid-grid"
    for name, data in before.items():
        assert (w / "cells" / name).read_bytes() == data  # byte for byte, not retrained
    assert trained_before >= len(before) and len(res["cells"]) == n
    assert res["trained"] == n - trained_before
    assert sum(c.get("cached", False) for c in res["cells"]) == len(before)


def test_dev_phase_never_builds_or_scores_the_final_store(tiny):
    w, _, res, _ = tiny
    assert res["phase"] == "dev" and res["scored_on"] == "dev"
    assert not list(w.glob("test_final*"))
    assert all(list(c["scores"]) == ["dev"] for c in res["cells"])
    assert (w / "results-dev.json").exists() and not (w / "results.json").exists()


def test_the_run_reports_the_design(tiny):
    w, _, res, _ = tiny
    from simdex.pool import Pool

    task = np.asarray(Pool.open(w / "pool").column("task"))  # the haystack, by its weights
    assert 0.02 < np.mean(task == "flick") < 0.1 and np.mean(task == "tap") > 0
    assert res["world"]["relevant"] < 0.3
    a = res["analysis"]
    assert set(a["savings"]) == set(cd.HUMAN_ARMS)
    assert {c["arm"] for c in res["cells"]} == set(cd.ARMS)
    q = a["mining"]["0.5"]
    assert q["ideal_precision"] == 1.0 and 0 < q["random_relevant"] < q["precision"]
    # one human budget at every scale; the sweep's at 0.5x
    counts = {(c["scale"], c["tag"]) for c in res["cells"]}
    assert (0.5, "r1") in counts and (1.0, "r1") not in counts
    assert res["frozen"]["rq2_declared"]["contrast"].startswith("mean gain at <= 0.5x")
    from simdex.bench.cotrain_report import markdown

    md, n_cells = markdown(res, figures=False), len(res["cells"])
    assert "This is the `test` profile" in md and "beyond one std" not in md
    assert "S_ideal" in md and "RQ2, as declared" in md
    capped = sum(not c["stopped_early"] for c in res["cells"])
    assert capped > 0 and f"{capped} of {n_cells} cells ended at the cap" in md  # said
    # each score keeps its test episodes' sums: all of them once is the headline as scored
    from simdex.bench.cotrain_metric import headline_of

    sc = res["cells"][0]["scores"]["dev"]
    n_ep = len(sc["episodes"]["episode"])
    assert headline_of(sc, np.ones(n_ep))[0] == pytest.approx(sc["motion"])
    assert headline_of(sc, np.ones(n_ep), "hold_err")[0] == pytest.approx(sc["hold_motion"])
    assert a["test_episodes"] == n_ep >= 2 and f"draws and the {n_ep} test episodes" in md
    assert a["savings"]["+ mined"]["resamples"] == "draws and test episodes"
    row = next(r for r in a["table"] if r["arm"] == "robot only" and r["scale"] == 0.5)
    assert row["hold_motion"] > 0 and row["mse_mean_all"] > row["mse_mean_shared"]


def test_final_phase_reuses_the_models_and_scores_the_final_store(tiny):
    w, _, dev, _ = tiny
    models = sorted(p.name for p in (w / "models").iterdir())
    res = cs.run_benchmark(w, replace(TINY, phase="final"))
    assert sorted(p.name for p in (w / "models").iterdir()) == models
    # nothing trained now: the run's time is the dev phase's, which trained the models, and
    # this phase's scoring, both said (the dev record is the resumed run's: not a measure)
    assert res["trained"] == 0 and not any(c["trained_now"] for c in res["cells"])
    assert res["dev_run"]["total_s"] == dev["total_s"] and res["dev_run"]["cells"] == len(
        dev["cells"])
    from simdex.bench.cotrain_report import _time_target, _times, markdown

    assert "the dev phase" in _times(res) and "This final phase" in _times(res)
    # the same models read on both stores, side by side; a saving below 1 is said as such
    from simdex.bench.cotrain_report import reading, stores

    line = stores(res, res["analysis"])[0]
    assert "on the final store" in line and "on the dev store" in line
    assert stores(dev, dev["analysis"]) == []  # a dev run has one store
    a = json.loads(json.dumps(res["analysis"]))
    a["savings"]["+ mined"].update(S=0.8, lo=0.6, hi=0.9)
    assert any("lies below 1: + mined does worse" in x for x in reading(res, a))
    a["savings"]["+ mined"].update(S=1.2, lo=1.1, hi=1.4)
    assert any("excludes 1: + mined saves" in x for x in reading(res, a))
    # an ideal saving beyond the top scale (1x / 0.5x = 2x here) bounds the efficiency
    a["savings"]["+ ideal"].update(S=float("inf"), lo=1.5, hi=float("inf"))
    for arm in ("+ mined", "+ random"):  # as cd.savings leaves them: no finite ratio
        a["savings"][arm]["efficiency"] = float("nan")
    line = next(x for x in reading(res, a) if x.startswith("- Mining efficiency"))
    assert "is at most 0.20 (target ≥ 0.7: not met)" in line and "S_ideal ≥ 2×" in line
    assert f"{(dev['total_s'] + res['total_s']) / 60:.1f} min." in markdown(res, figures=False)
    timed = res | {"profile": "default"}
    assert "not measured by this run" in _time_target(timed)  # the dev phase was resumed
    fresh = timed | {"dev_run": res["dev_run"] | {"trained": len(res["cells"])}}
    assert "min (target ≤ 150 min: met)" in _time_target(fresh | {"total_s": 60.0} | {
        "dev_run": fresh["dev_run"] | {"total_s": 60.0}})
    late = fresh | {"total_s": 60.0, "dev_run": fresh["dev_run"] | {"total_s": 150 * 60.0}}
    assert "final phase): 151.0 min (target ≤ 150 min: not met)" in _time_target(late)
    # the same models: the dev store's scores and the kept steps are the dev phase's
    was = {c["name"]: c for c in dev["cells"]}
    for c in res["cells"]:
        assert c["scores"]["dev"] == was[c["name"]]["scores"]["dev"]
        assert c["best_step"] == was[c["name"]]["best_step"]
    assert res["scored_on"] == "final" and all(set(c["scores"]) == {"dev", "final"}
                                               for c in res["cells"])
    assert res["frozen"]["digest"] == dev["frozen"]["digest"]  # the same settings, frozen
    saved = json.loads((w / "results.json").read_text())
    assert saved["frozen"]["settings"]["rq2_low"] == 0.5 and saved["phase"] == "final"


def test_only_the_final_phase_names_the_final_store_in_the_code():
    import inspect

    src = inspect.getsource(cs)
    # built in one place, under the final phase; every test store opened through the guard
    assert src.count('"test_final') == 1
    at = src.index('"test_final')
    assert 'if cfg.phase == "final":' in src[src.rfind("\n", 0, at - 120):at]
    assert src.count("cd.open_test_store(") == 1 and "Store.open(path)" not in src


def test_the_sweep_and_the_proportional_arm_run_where_they_are_read():
    cfg = replace(cs.SavingConfig(), sweep_draws=10)
    at = cfg.sweep_at
    tags = cs._tags(cfg, at, 100, 220, 50, draw=0)
    assert set(tags) == {"fixed", "r1", "r3", "r10", "prop"} and tags["r10"] == 1000
    assert set(cs._tags(cfg, at, 100, 220, 50, draw=10)) == {"fixed", "prop"}  # past the sweep
    assert set(cs._tags(cfg, 0.25, 100, 220, 50, draw=0)) == {"fixed"}
    assert set(cs._tags(cfg, 2.0, 100, 220, 50, draw=0)) == {"fixed"}
    # mining is as deep for every draw at the sweep's scale: sized by its fullest draw
    assert max(cs._tags(cfg, at, 100, 220, 50).values()) == 1000
    assert list(cs.sweep_draws(cfg)) == list(range(10))
    cells = sum(1 + 3 * len(cs._tags(cfg, s, 100, 220, 50, d)) - 2 * ("prop" in
                cs._tags(cfg, s, 100, 220, 50, d)) for s in cfg.scales for d in cs.draws_at(cfg, s))
    assert cells == 480  # 720 before the cut
