"""Smoke runs of the retrieval and co-training benchmarks at toy size, and their parts.

Real components throughout: synthetic EgoDex files with rendered video, the Shadow-hand
retargeter and MuJoCo FK, FAISS, MiniLM, the optical-flow re-ranker, the reference policy.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from simdex.bench import data as bd
from simdex.errors import SimdexError


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("bench")


@pytest.fixture(scope="module")
def pool(work):
    from simdex.pool import Pool

    root = bd.write_human(work / "human", per_skill=3, seed=0, frames=(60, 80), workers=1,
                          real=False)
    return Pool.build(root, work / "pool", workers=1)


@pytest.fixture(scope="module")
def robot(work):
    return bd.robot_store(work, "robot", bd.TARGETS, 1, seed=1)


def test_robot_clips_are_the_datasets_video(robot):
    import cv2

    from simdex.sources.lerobot import LeRobotDataset

    ds = LeRobotDataset.open(robot.manifest["source_root"])
    assert ds.video_keys == ["observation.images.head"]
    assert robot.column("has_video").all()
    path, t0, t1 = ds.video(1)
    cap = cv2.VideoCapture(str(ds.root / path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and n == robot.n_frames
    assert round((t1 - t0) * 30) == robot.column("n_frames")[1]
    # the hands are drawn: coloured pixels (green left, red right) besides the grey grid
    colour = np.abs(frame.astype(int) - frame.mean(axis=2, keepdims=True)).max(axis=2) > 40
    assert colour.sum() > 50


def test_truth_and_wrong_wrist_offset(work, robot):
    assert sorted(bd.robot_truth(robot)) == sorted(bd.TARGETS)
    toml = bd.offset_embodiment(work / "robot_ds" / "embodiment", work / "emb_off",
                                (0.06, 0.03, 0.0))
    assert toml.read_text().count("offset = [0.06, 0.03, 0]") == 2
    bad = bd.robot_store(work, "robot_off", bd.TARGETS, 1, seed=1, embodiment=toml)
    a, b = np.asarray(robot.action, np.float32), np.asarray(bad.action, np.float32)
    assert a.shape == b.shape and np.abs(a - b).max() > 0.01  # fingertips moved by the offset


def test_cascade_beats_random_and_lists_are_scored(work, pool, robot):
    from simdex.bench.retrieval import random_baseline
    from simdex.bench.runs import RetrievalConfig, mine_config, run_config, score_runs, slug

    cfg = RetrievalConfig(recall_k=400)
    names = ["pose: recall", "pose: recall + rank", "pose: recall + rank + rerank"]
    for name in names:
        run_config(robot, pool, work / "runs" / slug(name), mine_config(name, cfg),
                   work / "flow_cache")
    res = score_runs(robot, pool, work / "runs", names, cfg)
    rnd = random_baseline(robot, pool, res[names[1]]["mined"], 0, work / "random")
    for r in res.values():
        assert all(0.0 <= v <= 1.0 for v in r["p"].values())
        assert abs(sum(r["shares"].values()) - 1.0) < 1e-9
    # 3 of 14 skills are targets: random is near 3/14 of samples, chance precision near 1/14
    assert rnd["p"][1] < 0.2
    assert res["pose: recall + rank"]["p"][1] > 2 * rnd["p"][1]
    assert 1.0 - res["pose: recall + rank"]["shares"]["other"] > 1.0 - rnd["shares"]["other"]
    # a re-ranked list is its 30 followed by the rest of Stage II's list
    assert res[names[2]]["list_len"] >= min(res[names[1]]["list_len"], 30)


def test_subsequence_dtw_finds_an_embedded_query():
    from simdex.bench.peers import subsequence_dtw

    rng = np.random.default_rng(0)
    traj = rng.normal(size=(2, 40, 3))                   # (E, T, F)
    query = traj[1, 12:20].copy()                        # (W, F)
    cost = np.linalg.norm(query[None, :, None, None] - traj[None, None], axis=-1)
    total, start = subsequence_dtw(cost.astype(np.float32), np.array([40, 40]))
    assert total[0, 1] == pytest.approx(0.0, abs=1e-6) and start[0, 1] == 12
    assert total[0, 0] > 1.0
    # padding past a trajectory's length is never matched
    total2, _ = subsequence_dtw(cost.astype(np.float32), np.array([40, 15]))
    assert total2[0, 1] > 0.5


def test_peers_return_one_entry_per_episode(pool, robot):
    from simdex.bench.peers import exhaustive_search, strap_search
    from simdex.cascade.mine import anchor_samples

    anchors = anchor_samples(robot, 40)
    for fn in (exhaustive_search, strap_search):
        lists = fn(robot, anchors, pool, keep=20)
        assert len(lists) == len(anchors)
        assert all(len(np.unique(e)) == len(e) == min(20, pool.n_episodes) for e in lists)
        truth = bd.robot_truth(robot)[robot.sample_episode[anchors]]
        task = np.asarray(pool.column("task"))
        p1 = np.mean([task[e[0]] == t for e, t in zip(lists, truth, strict=True)])
        assert p1 > 1 / 14  # better than chance on the 14 skills


def test_cotrain_smoke(work, tmp_path, caplog):
    from simdex.bench.cotrain import (
        QUICK,
        STREAMS,
        cotrain_markdown,
        paired_gain,
        run_benchmark,
    )

    cfg = replace(QUICK, base_episodes=1, scales=(1.0,), pool_samples=4000, seeds=(0, 1),
                  max_steps=4, val_every=2, eval_samples=16, workers=1, flywheel_rounds=0,
                  g1_train=())
    res = run_benchmark(tmp_path / "cotrain", cfg)
    assert [c["stream"] for c in res["cells"]] == list(STREAMS)
    for c in res["cells"]:
        for key in ("mse_shared", "mse_all", "mse_mean_shared", "es_shared"):
            assert np.isfinite(c[key][0]) and c[key][0] > 0
        assert c["val_rule"] == ["windows + refit"]  # one episode per skill: the fallback, named
        assert c["steps"][0] <= 4
    mined = next(c for c in res["cells"] if c["stream"] == "robot + mined")
    assert mined["human_samples"] > 0 and mined["target_share"] > 3 / 14
    # each training seed its own draw of demonstrations (same size, other episodes) and of
    # random human samples; draw_per_seed=False: every seed on draw 0
    from simdex.bench.cotrain import grid_tasks, prepare
    from simdex.store import Store, store_checksum

    def inputs(c):
        tasks, _ = grid_tasks(tmp_path / "cotrain", c, prepare(tmp_path / "cotrain", c))
        return {(t[6].split("_s")[0], t[5]): (t[2], t[3]) for t in tasks}

    own = inputs(cfg)
    r0, r1 = (Store.open(own[("1ep_robot_only", s)][0]) for s in (0, 1))
    assert len(np.unique(r0.sample_episode)) == len(np.unique(r1.sample_episode)) == 3
    assert store_checksum(r0) != store_checksum(r1)
    assert own[("1ep_robot_random", 0)][1] != own[("1ep_robot_random", 1)][1]
    one = inputs(replace(cfg, draw_per_seed=False))
    assert one[("1ep_robot_only", 0)] == one[("1ep_robot_only", 1)] == own[("1ep_robot_only", 0)]
    g = paired_gain(res["cells"], "mse_mean_shared", 1.0)
    assert len(g["seeds"]) == 2 and g["lo"] <= g["gain"] <= g["hi"]
    md = cotrain_markdown(res, figures=False)
    assert "robot + mined" in md and "±" in md and "**Targets**" in md
    again = run_benchmark(tmp_path / "cotrain", cfg)  # cached cells: same numbers

    def strip(cells):
        return json.dumps([{k: v for k, v in c.items() if k != "cached"} for c in cells])

    assert strip(again["cells"]) == strip(res["cells"])
    assert all(c["cached"] == 2 for c in again["cells"])
    # a cached result that cannot be read is scored again from its trained model, named in a
    # warning, with the same numbers; results.json is whole JSON
    broken = sorted((tmp_path / "cotrain" / "cells").glob("*.json"))[0]
    broken.write_text(broken.read_text()[:20])
    with caplog.at_level(logging.WARNING):
        healed = run_benchmark(tmp_path / "cotrain", cfg)
    assert any(str(broken) in r.getMessage() and "unreadable cached result" in r.getMessage()
               for r in caplog.records)
    timed = ("cached", "train_s", "train_s_sum")  # the rescored cell is timed again
    assert ([{k: v for k, v in c.items() if k not in timed} for c in healed["cells"]]
            == [{k: v for k, v in c.items() if k not in timed} for c in res["cells"]])
    assert sum(c["cached"] for c in healed["cells"]) == 2 * len(STREAMS) - 1
    assert json.loads(broken.read_text())["steps"] <= 4
    assert json.loads((tmp_path / "cotrain" / "results.json").read_text())["cells"]
    res = healed  # the cache holds the rescored cell's timing now
    # a run cut short: only the trained cells, the others named
    record = (tmp_path / "cotrain" / "results.json").read_bytes()
    part = run_benchmark(tmp_path / "cotrain", replace(cfg, seeds=(0, 1, 2)), cached_only=True)
    # the view of the cache never replaces the record of the run that trained the cells
    assert (tmp_path / "cotrain" / "results.json").read_bytes() == record
    assert json.loads((tmp_path / "cotrain" / "results-cached.json").read_text())["cached_only"]
    assert strip(part["cells"]) == strip(res["cells"])
    assert sorted(part["missing"]) == sorted(f"1ep_{a}_s2" for a in
                                             ("robot_only", "robot_random", "robot_mined"))
    assert "Not finished" in cotrain_markdown(part, figures=False)
    assert not (tmp_path / "cotrain" / "robot_1_d2").exists()  # trains and builds nothing
    with pytest.raises(SimdexError, match="no benchmark inputs"):
        run_benchmark(tmp_path / "empty", cfg, cached_only=True)
    # other settings are other cells, never the cached ones under a new caption
    cells = sorted(p.name for p in (tmp_path / "cotrain" / "cells").glob("*.json"))
    longer = run_benchmark(tmp_path / "cotrain", replace(cfg, max_steps=6))
    assert len(list((tmp_path / "cotrain" / "cells").glob("*.json"))) == 2 * len(cells)
    assert json.dumps(longer["cells"]) != json.dumps(res["cells"])
    # a scoring setting alone: new cells, scored again, from the same trained models
    models = sorted(p.name for p in (tmp_path / "cotrain" / "models").iterdir())
    rescored = run_benchmark(tmp_path / "cotrain", replace(cfg, k_samples=3))
    assert sorted(p.name for p in (tmp_path / "cotrain" / "models").iterdir()) == models
    assert all(c["cached"] == 0 for c in rescored["cells"])
    for a, b in zip(rescored["cells"], res["cells"], strict=True):
        assert a["steps"] == b["steps"] and a["mse_mean_shared"] != b["mse_mean_shared"]
    # cells at one timestep per token keep the keys they had before patches existed
    from simdex.bench.cotrain import EVAL_SETTINGS, TRAIN_SETTINGS, cell_key
    from simdex.store import Store

    robot, held = Store.open(tmp_path / "cotrain" / "robot_1"), Store.open(
        tmp_path / "cotrain" / "heldout")
    before = tuple(k for k in TRAIN_SETTINGS + EVAL_SETTINGS if k != "patch")
    one = cell_key(replace(cfg, patch=1), 0, robot, None, held)
    assert one == cell_key(replace(cfg, patch=1), 0, robot, None, held, settings=before)
    assert cell_key(replace(cfg, patch=3), 0, robot, None, held) != one
    # likewise cells without dropout keep their keys; with it, they are other cells
    before = tuple(k for k in TRAIN_SETTINGS + EVAL_SETTINGS if k != "dropout")
    zero = cell_key(cfg, 0, robot, None, held)
    assert zero == cell_key(cfg, 0, robot, None, held, settings=before)
    assert cell_key(replace(cfg, dropout=0.1), 0, robot, None, held) != zero
    # refit was a flag for the fallback split: its rules keep the keys the flag gave, and
    # "always" (a refit after whole-episode splits too) trains other cells
    def key(refit):
        return cell_key(replace(cfg, refit=refit), 0, robot, None, held)

    assert key("fallback") == key(True) and key("never") == key(False)
    before = tuple(k for k in TRAIN_SETTINGS + EVAL_SETTINGS if k != "refit")
    assert key("never") == cell_key(cfg, 0, robot, None, held, settings=before)
    assert len({key("always"), key("fallback"), key("never")}) == 3


def test_cotrain_inputs_do_not_depend_on_the_workers(tmp_path):
    """Each draw's inputs are built side by side; on 1 or 2 processes, the same inputs."""
    from simdex.bench.cotrain import QUICK, prepare
    from simdex.cascade.run import Run

    cfg = replace(QUICK, base_episodes=1, scales=(1.0,), pool_samples=4000, seeds=(0, 1))
    one, two = (prepare(tmp_path / f"w{w}", replace(cfg, workers=w)) for w in (1, 2))
    for k in (0, 1):  # two units, so two processes build them side by side
        a, b = one["scales"][1.0]["draws"][k], two["scales"][1.0]["draws"][k]
        assert a["robot_samples"] == b["robot_samples"] > 0 and a["count"] == b["count"] > 0
        for run in ("mined", "random"):
            assert np.array_equal(Run.open(a[run]).samples(), Run.open(b[run]).samples())
    assert not np.array_equal(Run.open(one["scales"][1.0]["draws"][0]["mined"]).samples(),
                              Run.open(one["scales"][1.0]["draws"][1]["mined"]).samples())


def test_cotrain_flywheel_shares_the_work_list_and_reuses_the_grid_cell_it_equals(tmp_path):
    """The one-shot arm takes the grid's mined cell's scores exactly when it would train on the
    same samples (same robot store and settings); else it trains. Here the hub cap of the
    grid's run binds (one sample apart), so it trains: the reuse itself is checked below."""
    from simdex.bench.cotrain import QUICK, cotrain_markdown, run_benchmark
    from simdex.train.data import load_mined

    cfg = replace(QUICK, base_episodes=1, scales=(1.0,), pool_samples=4000, seeds=(0, 1),
                  max_steps=4, val_every=2, eval_samples=16, workers=1, flywheel_rounds=2,
                  flywheel_scale=1.0, g1_train=())
    w = tmp_path / "cotrain"
    res = run_benchmark(w, cfg)
    mined = next(c for c in res["cells"] if c["stream"] == "robot + mined")
    seeds = res["flywheel"]["seeds"]
    assert [s["seed"] for s in seeds] == [0, 1]
    for i, s in enumerate(seeds):
        one, out = s["scores"]["one-shot"], next(w.glob(f"flywheel/s{s['seed']}-*"))
        # each seed's grid cell: its own draw's mined run
        grid_samples = load_mined(w / "runs" / ("mined_1" + ("_d1" if i else "")),
                                  w / "pool")[1]
        same = np.array_equal(load_mined(out / "one-shot" / "human", w / "pool")[1],
                              grid_samples)
        assert bool(one.get("grid_cell")) == same == (not (out / "one-shot" / "model").exists())
        if same:
            assert one["mse_mean_shared"] == mined["mse_mean_shared_seeds"][i]
        assert np.isfinite(one["mse_mean_shared"]) and one["samples"] == s["budget"]
        assert {"round 1", "round 2"} <= set(s["scores"])
    assert res["flywheel_s"] > 0 and res["train_wall_s"] > 0
    md = cotrain_markdown(res, figures=False)
    assert "**Flywheel**" in md and "one-shot (uniform, whole budget)" in md
    again = run_benchmark(w, cfg, cached_only=True)  # all from the cache
    assert [s["scores"] for s in again["flywheel"]["seeds"]] == [s["scores"] for s in seeds]
    assert not again["missing"]


def test_cotrain_g1_row_gives_each_seed_its_own_training_episodes(tmp_path):
    """The real G1 row: each seed trains on its own seeded order of the training episodes,
    against the same fixed test episodes; --one-draw puts both seeds on draw 0."""
    from pathlib import Path

    from simdex.bench.cotrain import QUICK, prepare_g1

    cfg = replace(QUICK, g1_train=(2,), g1_test=3, g1_seeds=(0, 1))
    g = prepare_g1(tmp_path, cfg, Path(__file__).resolve().parents[1] / "data")
    draws = g["scales"][2]["draws"]
    assert sorted(draws) == [0, 1] and g["draw_per_seed"]

    def source_episodes(store) -> list:  # the G1 episodes the store was imported from
        ds = Path(store.manifest["source_root"])
        return json.loads((ds / "meta" / "simdex_subset.json").read_text())["episodes"]

    ids = [source_episodes(draws[k]["robot"]) for k in (0, 1)]
    assert len(ids[0]) == len(ids[1]) == 2 and ids[0] != ids[1]
    assert not set(ids[0] + ids[1]) & set(g["test_episodes"])
    assert draws[0]["random"] != draws[1]["random"]
    one = prepare_g1(tmp_path, replace(cfg, draw_per_seed=False), tmp_path.parent / "none")
    assert one is None  # no G1 data there: no row, not an error
    shared = prepare_g1(tmp_path, replace(cfg, draw_per_seed=False),
                        Path(__file__).resolve().parents[1] / "data")
    assert sorted(shared["scales"][2]["draws"]) == [0] and not shared["draw_per_seed"]
    # cached_only builds no draw: a third seed's draw is None (its cells missing), a size never
    # prepared is left out, and the draws that were built are shown
    view = prepare_g1(tmp_path, replace(cfg, g1_train=(2, 5), g1_seeds=(0, 1, 2)),
                      Path(__file__).resolve().parents[1] / "data", cached_only=True)
    assert view["scales"][2]["draws"][2] is None and sorted(view["scales"]) == [2]
    assert view["scales"][2]["draws"][1]["robot"].n_samples == draws[1]["robot"].n_samples
    assert not (tmp_path / "g1" / "train_2_d2").exists()


def test_a_one_shot_arm_marked_as_the_grid_cell_takes_that_cells_scores():
    from simdex.bench.cotrain import flywheel_result

    grid = [("w", {}, "robot", "mined", "held", seed, f"c{seed}") for seed in (0, 1)]
    cells = [{"mse_mean_shared": 0.5, "steps": 40, "cached": True, "train_s": 3.0}, None]
    fly = [("w", {}, "robot", "pool", "held", seed, "mined") for seed in (0, 1)]
    runs = [{"seed": s, "scores": {"round 1": {}, "one-shot": {"grid_cell": True,
                                                                "samples": 9}}} for s in (0, 1)]
    missing: list = []
    out = flywheel_result(fly, 0.5, {"scales": {0.5: {"episodes": 4}}}, runs, grid, cells,
                          missing)
    assert [s["seed"] for s in out["seeds"]] == [0]
    assert out["seeds"][0]["scores"]["one-shot"] == {"mse_mean_shared": 0.5, "steps": 40,
                                                     "samples": 9, "grid_cell": True}
    assert missing == ["flywheel seed 1"]  # its grid cell was never trained


def test_robot_data_saving_interpolates_on_log_scale():
    from simdex.bench.cotrain import crossing, robot_saving

    scales = np.array([0.25, 0.5, 1.0, 2.0, 4.0])
    errs = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    assert crossing(scales, errs, 2.5) == pytest.approx(2 ** 0.5)  # halfway from 1x to 2x
    assert crossing(scales, errs, 0.5) == float("inf") and crossing(scales, errs, 6.0) == 0.0
    cells = []
    for s, e in zip(scales, errs, strict=True):
        cells.append({"scale": s, "stream": "robot + random", "m_seeds": [e - 0.1, e + 0.1]})
        cells.append({"scale": s, "stream": "robot + mined", "m_seeds": [e - 1.6, e - 1.4]})
    sav = robot_saving(cells, metric="m", n_boot=200)
    # mined at 0.5x scores 2.5, which random reaches at 2^0.5 x: a saving of 2^0.5 / 0.5
    assert sav["factor"] == pytest.approx(2 ** 0.5 / 0.5)
    assert sav["lo"] <= sav["factor"] <= sav["hi"] and len(sav["per_seed"]) == 2
    # a seed whose random curve never reaches mined's error: an infinite bound, never NaN
    for c in cells:
        if c["stream"] == "robot + mined" and c["scale"] == 0.5:
            c["m_seeds"] = [2.5, -10.0]
    sav = robot_saving(cells, metric="m", n_boot=200)
    assert sav["per_seed"][1] == float("inf") and sav["hi"] == float("inf")
    assert np.isfinite(sav["lo"])


def test_rq2_per_seed_differences_the_low_and_high_scales_gains_within_each_seed():
    from simdex.bench.cotrain import rq2_per_seed

    pg = {0.25: {"seed_ids": [0, 1, 2], "seeds": [10.0, 20.0, 30.0]},
          0.5: {"seed_ids": [0, 1, 2], "seeds": [0.0, 10.0, 20.0]},
          2.0: {"seed_ids": [0, 1, 2], "seeds": [5.0, 5.0, 5.0]},
          4.0: {"seed_ids": [1, 2], "seeds": [1.0, 3.0]}}
    m, lo, hi = rq2_per_seed(pg)
    # seeds 1 and 2 are at every scale: (15 - 3) and (25 - 4)
    assert m == pytest.approx(16.5) and lo < m < hi
    assert rq2_per_seed({0.25: pg[0.25]}) is None


def test_rq2_reads_each_human_arm_against_robot_only():
    from simdex.bench.cotrain import rq2_against_robot_only

    # errors per (scale, arm) on two seeds: both arms help at 0.25x, random hurts at 2x
    errs = {(0.25, "robot only"): 10.0, (0.25, "robot + random"): 9.0,
            (0.25, "robot + mined"): 8.0, (2.0, "robot only"): 5.0,
            (2.0, "robot + random"): 6.0, (2.0, "robot + mined"): 4.5}
    cells = [{"scale": s, "stream": a, "mse_mean_shared": [e, 0.0],
              "mse_mean_shared_seeds": [e, e]} for (s, a), e in errs.items()]
    got = rq2_against_robot_only(cells)
    assert got["robot + mined"] == pytest.approx((20.0, 10.0))
    assert got["robot + random"] == pytest.approx((10.0, -20.0))
    # no scale at or above 2x: nothing to read
    assert rq2_against_robot_only([c for c in cells if c["scale"] < 1]) is None


def test_cli_registers_both_benchmarks():
    out = subprocess.run([sys.executable, "-m", "simdex", "bench", "--help"], text=True,
                         capture_output=True, check=True).stdout
    assert "retrieval" in out and "cotrain" in out


def test_cotrain_flags_make_the_config():
    from simdex.bench.cotrain import CotrainConfig, config_from_args
    from simdex.cli import build_parser

    def cfg(*flags):
        return config_from_args(build_parser().parse_args(["bench", "cotrain-v1", *flags]))

    assert cfg() == replace(CotrainConfig(), workers=cfg().workers)
    assert cfg().draw_per_seed and not cfg("--one-draw").draw_per_seed
    five = cfg("--seeds", "5", "--parts", "grid")
    assert five.seeds == (0, 1, 2, 3, 4) and five.flywheel_rounds == 0 and five.g1_train == ()
    assert cfg().dropout == 0.0 and cfg("--dropout", "0.1").dropout == 0.1
    from simdex.bench.cotrain import train_config

    assert train_config(cfg("--dropout", "0.1"), 0).policy.dropout == 0.1
    # the benchmark refits after the fallback split unless asked (its 45-minute budget);
    # --large and --refit always refit after every split, as simdex train does
    assert cfg().refit == train_config(cfg(), 0).refit == "fallback"
    assert train_config(cfg("--refit", "always"), 0).refit == "always" == cfg("--large").refit
    assert cfg("--refit", "never").refit == "never"
    # a results file from when refit was a flag reads as its rule (the default run's check)
    from simdex.bench.cotrain import _read_as_now

    assert _read_as_now({"refit": True, "seeds": [0]}) == {"refit": "fallback", "seeds": [0]}
    assert _read_as_now({"refit": False})["refit"] == "never"


def test_cotrain_tasks_start_costliest_first_and_return_in_order():
    from simdex.bench.cotrain import CotrainConfig, _map

    tasks = [-3, 1, -7, 2]
    ran: list = []

    def fn(t):  # one worker runs in this process, in submission order
        ran.append(t)
        return abs(t)

    assert _map(replace(CotrainConfig(), workers=1), fn, tasks, abs) == [3, 1, 7, 2]
    assert ran == [-7, -3, 2, 1]
    assert _map(replace(CotrainConfig(), workers=2), abs, tasks, abs) == [3, 1, 7, 2]


def test_a_section_is_written_under_its_command_and_date(tmp_path):
    import datetime as dt

    from simdex.bench import write_section

    doc = tmp_path / "bench.md"
    when = dt.datetime(2026, 12, 19, 20, 3, tzinfo=dt.UTC).timestamp()
    write_section("demo", "body one", command="simdex bench demo", doc=doc, when=when)
    write_section("other", "body two", command="simdex bench other", doc=doc)
    note = "### Notes on the demo section (by hand)\n\nA probe of the run above.\n"
    doc.write_text(doc.read_text().replace("<!-- /bench:demo -->\n",
                                           "<!-- /bench:demo -->\n\n" + note))
    write_section("demo", "body three", command="simdex bench demo", doc=doc, when=when)
    text = doc.read_text()
    assert text.count(note) == 1  # the hand-written notes after a section survive its rerun
    assert text.index("<!-- /bench:demo -->") < text.index(note) < text.index("body two")
    # replaced in place, not appended; a re-rendered section keeps the run's date
    assert "body one" not in text and text.count("<!-- bench:demo -->") == 1
    demo = text[text.index("<!-- bench:demo -->"):text.index("<!-- /bench:demo -->")]
    assert "body three" in demo and "*Date:* 2026-12-19 20:03 UTC" in demo
    assert "*Command:* `simdex bench demo`" in demo and "body two" in text


def _g1_rows(val: dict[tuple[int, str], tuple[float, float]], human: dict[int, int]):
    """G1 rows as ``grid_rows`` makes them, from two seeds' cell results per (size, arm)."""
    from simdex.bench.cotrain import _summary

    keys = ("mse_shared", "mse_all", "mse_mean_shared", "mse_mean_all", "es_shared", "es_all",
            "es_all_norm", "es_shared_norm", "baseline_mean_shared", "baseline_hold_shared",
            "baseline_mean_all", "baseline_hold_all")
    rows = []
    for (n, arm), losses in val.items():
        cells = [{**{k: 0.01 * (1 + i + len(arm)) for k in keys}, "steps": 100, "best_step": 50,
                  "stopped_early": True, "val_rule": "episodes", "seed": i, "train_s": 1.0,
                  "val_loss": v} for i, v in enumerate(losses)]
        rows.append({"scale": n, "episodes": n, "stream": arm, "overlap_mined_random": 0.1,
                     "human_samples": 0 if arm == "robot only" else human[n],
                     **_summary(cells)})
    return rows


def test_g1_part_reads_validation_loss_and_the_subset_cap():
    from simdex.bench.cotrain import _g1_md

    val = {(2, "robot only"): (1.0, 1.2), (2, "robot + random"): (1.5, 1.7),
           (2, "robot + mined"): (1.3, 1.1), (5, "robot only"): (0.8, 0.8),
           (5, "robot + random"): (1.0, 1.0), (5, "robot + mined"): (1.2, 1.4)}
    g1 = {"rows": _g1_rows(val, {2: 43, 5: 66}), "pool_samples": 1330, "pool_valid": 1302,
          "pool_episodes": 9, "pool_tasks": "t 9", "test_episodes": [80, 99],
          "test_samples": 10, "subset_cap": 66, "united": {"2": 43, "5": 94},
          "human_playback": {"5": 4.42, "2": 4.3}}
    md = "\n".join(_g1_md(g1, batch=32, per_anchor=3))
    assert "does: 4.30× at 2 eps, 4.42× at 5 eps). Errors in G1 units." in md
    assert "at most 66 samples (5% of the pool" in md and "unite to more at 5 eps (94)." in md
    assert "each of 43 human samples is drawn about 372 times per 1,000 steps" in md  # 16/43
    assert "robot only / + random / + mined): 2 eps 1.10 / 1.60 / 1.20; 5 eps 0.80 / 1.00 " \
           "/ 1.30." in md
    assert "Mined ends below random at 1 of 2 sizes." in md
    # _g1_rows scores an arm by the length of its name: robot only < + mined < + random
    assert "Below robot only (mean of K, mean over seeds): robot + mined 88-D at no size;" in md
    assert "Both human arms end above robot only at every size" in md
    assert "| 1.100 ± 0.141 |" in md  # the validation-loss column: mean ± sample std
    # a human arm below robot only: the sentence that reads the pull away is not written
    val[(5, "robot + mined")] = (0.7, 0.7)
    md = "\n".join(_g1_md({**g1, "rows": _g1_rows(val, {2: 43, 5: 66}), "human_playback": {}},
                          32, 3))
    assert "random draw. Errors in G1 units." in md  # no rates recorded: no clause
    assert "Mined ends below random at 2 of 2 sizes." in md and "Both human arms" not in md


def test_cached_cells_take_their_validation_loss_from_the_model(tmp_path):
    from simdex.bench.cotrain import _with_val_loss

    model = tmp_path / "model"
    model.mkdir()
    (model / "model.json").write_text(json.dumps({"val": {"best_loss": 0.77}}))
    assert _with_val_loss({"steps": 5}, model) == {"steps": 5, "val_loss": 0.77}
    assert _with_val_loss({"val_loss": 0.5}, model)["val_loss"] == 0.5  # its own record wins
    assert "val_loss" not in _with_val_loss({}, tmp_path / "never_trained")
