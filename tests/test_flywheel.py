"""Closed-loop adaptive mining (issue 19): a real G1 subset against the real EgoDex pool."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
from conftest import G1
from test_train import TINY

from simdex.bench.data import lerobot_subset
from simdex.cascade.run import Run
from simdex.train.data import ChunkSource, validation_split
from simdex.train.evaluate import item_errors
from simdex.train.flywheel import FlywheelConfig, allocate, flywheel
from simdex.train.loop import TrainConfig, load_policy

torch.set_num_threads(1)
TRAIN = TrainConfig(steps=40, batch_size=8, warmup=2, policy=TINY, checkpoint_every=40,
                    patience=1, val_every=10, val_samples=16)


@pytest.fixture(scope="module")
def g1_small(tmp_path_factory):
    from simdex.robot import RobotStore

    root = tmp_path_factory.mktemp("fly")
    ds = lerobot_subset(G1, root / "ds", [0, 1, 2, 3, 4, 5])
    return RobotStore.import_dataset(ds, "g1_inspire", root / "robot", workers=1)


def test_allocation_follows_the_weights_and_never_counts_a_sample_twice():
    lists = [np.array([1, 2, 3, 4, 5]), np.array([2, 6, 7, 8, 9]), np.array([10, 11])]
    got, ranks = allocate(lists, np.array([1.0, 3.0, 0.0]), 8, used={1})
    assert len(got) == len(set(got.tolist())) == 8 and 1 not in got.tolist()
    assert set(got.tolist()) >= {6, 7, 8, 9}  # the heavier anchor took its whole list
    assert ranks.min() >= 1
    # more than the lists hold: everything unused, no more
    got, _ = allocate(lists, np.ones(3), 100, used=set())
    assert sorted(got.tolist()) == list(range(1, 12))


def test_flywheel_lineage_budget_and_rounds(g1_small, real_pool, tmp_path):
    res = flywheel(g1_small.path, real_pool.path, tmp_path / "fw",
                   FlywheelConfig(rounds=2, per_anchor=2, train=TRAIN))
    assert res.stopped == "" and [r["round"] for r in res.rounds] == [1, 2]
    one = Run.open(res.one_shot).samples()
    r1 = Run.open(tmp_path / "fw" / "round-1" / "human").samples()
    r2 = Run.open(tmp_path / "fw" / "round-2" / "human").samples()
    # equal budget: the adaptive total is the one-shot arm's count, with no sample twice
    assert len(one) == res.budget == len(r2) == len(set(r2.tolist()))
    assert set(r1.tolist()) <= set(r2.tolist()) and len(r1) == round(res.budget / 2)
    assert res.rounds[1]["new"] == res.budget - len(r1)
    assert res.rounds[1]["weight_max_over_mean"] > 1.0  # round 2's anchors are not alike
    assert res.rounds[1]["val_windows"] > 0 and res.rounds[0]["weights"] == "uniform"
    m1 = json.loads((tmp_path / "fw" / "round-1" / "model" / "model.json").read_text())
    m2 = json.loads((tmp_path / "fw" / "round-2" / "model" / "model.json").read_text())
    assert m1["lineage"]["parent_model"] is None and m1["lineage"]["round"] == 1
    assert m2["lineage"]["parent_model"] == str((tmp_path / "fw" / "round-1" / "model").resolve())
    assert m2["lineage"]["human_run"] == m2["inputs"]["human"]
    assert json.loads((tmp_path / "fw" / "flywheel.json").read_text())["budget"] == res.budget
    # round 2's weights are the errors of round 1's validated run on its held-out windows, not
    # of its refit on every window (which trained on them)
    assert m1["val"]["refit"]["step"] == m1["val"]["best_step"]
    held = ChunkSource(g1_small, validation_split(g1_small, TRAIN.val_frac).val)
    errs = {}
    for refit in (False, True):
        policy, norm, _ = load_policy(tmp_path / "fw" / "round-1" / "model", refit=refit)
        errs[refit] = float(item_errors(policy, norm, held, k_samples=FlywheelConfig().k_samples,
                                        seed=TRAIN.seed).mean())
    assert res.rounds[1]["val_error_mean"] == pytest.approx(errs[False])
    assert errs[True] != pytest.approx(errs[False])


def test_a_round_that_mines_nothing_new_stops_early(g1_small, real_pool, tmp_path, caplog):
    with caplog.at_level(logging.WARNING):
        res = flywheel(g1_small.path, real_pool.path, tmp_path / "fw",
                       FlywheelConfig(rounds=3, per_anchor=1, depth=1, budget=10**6,
                                      train=TRAIN))
    assert len(res.rounds) == 1 and "round 2 mines nothing new" in res.stopped
    assert any("mines nothing new" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "fw" / "round-2").exists()


def test_cli_flywheel(g1_small, real_pool, tmp_path, capsys):
    from simdex.cli import main

    rc = main(["flywheel", str(g1_small.path), "--pool", str(real_pool.path), "--out",
               str(tmp_path / "fw"), "--rounds", "1", "--per-anchor", "1", "--steps", "20",
               "--batch-size", "8", "--patch", "5", "--no-refit", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    model = json.loads((tmp_path / "fw" / "round-1" / "model" / "model.json").read_text())
    assert model["policy"]["patch"] == 5 and model["train"]["refit"] == "never"
    assert out["budget"] == len(Run.open(tmp_path / "fw" / "round-1" / "human").samples())
