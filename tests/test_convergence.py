"""Training to convergence and the scores of sampled chunks (issue 19): early stopping on a
validation split of the robot training data, its fallback rule, and the energy score."""

from __future__ import annotations

import json
import logging
from dataclasses import replace

import numpy as np
import pytest
import torch
from test_train import TINY, _store

from simdex.errors import InputError, SimdexError
from simdex.layout import HORIZON
from simdex.store import Store
from simdex.train.data import ChunkSource, validation_split
from simdex.train.evaluate import energy_score, evaluate
from simdex.train.loop import TrainConfig, load_policy, train

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("conv")
    return {"many": _store(root, "many", "robot", 10, 45, 4),   # 5 episodes per task
            "one": _store(root, "one", "robot", 1, 120, 5),      # a single episode
            "short": _store(root, "short", "robot", 3, 40, 8),   # 10 windows each
            "heldout": _store(root, "heldout", "robot", 2, 45, 6)}


def test_energy_score_matches_a_direct_computation():
    rng = np.random.default_rng(0)
    k, n = 5, 4
    x = rng.normal(size=(k, n, 3, 6))
    y = rng.normal(size=(n, 3, 6))
    m = rng.random((n, 3, 6)) > 0.3
    got = energy_score(x, y, m)
    for i in range(n):
        xs = [x[a, i][m[i]] for a in range(k)]
        fit = np.mean([np.linalg.norm(v - y[i][m[i]]) for v in xs])
        spread = sum(np.linalg.norm(xs[a] - xs[b]) for a in range(k) for b in range(k) if a != b)
        assert got[i] == pytest.approx(fit - spread / (2 * k * (k - 1)), rel=1e-12)
    # one sample: the error's norm; a point mass on the target scores 0
    assert energy_score(x[:1], y, m) == pytest.approx(
        np.sqrt((np.where(m, x[0] - y, 0) ** 2).reshape(n, -1).sum(1)))
    assert np.allclose(energy_score(np.stack([y] * 3), y, m), 0.0)
    # spread that misses the target scores worse than the same spread around it
    around = np.stack([y + 0.1, y - 0.1])
    assert (energy_score(around + 1.0, y, m) > energy_score(around, y, m)).all()


def test_validation_split_holds_out_whole_episodes_spread_over_the_store(stores):
    st = Store.open(stores["many"])
    split = validation_split(st, 0.2)
    assert split.rule == "episodes" and split.reason == ""
    val_eps = np.unique(st.sample_episode[split.val])
    tasks = st.column("task")
    assert len(val_eps) == 2 and sorted(tasks[val_eps].tolist()) == ["pour", "stack"]
    assert not set(st.sample_episode[split.train]) & set(val_eps)
    assert len(split.train) + len(split.val) == st.n_samples


def test_a_single_episode_falls_back_to_its_last_windows_and_warns(stores, caplog):
    st = Store.open(stores["one"])
    with caplog.at_level(logging.WARNING):
        split = validation_split(st, 0.2)
    assert split.rule == "windows" and "1 episode (< 5)" in split.reason
    assert any("validation split" in r.getMessage() for r in caplog.records)
    starts = st.sample_start
    assert len(split.val) >= 1 and len(split.train) >= 1
    # no frame of a validation window is in a training chunk
    assert (starts[split.train] + HORIZON).max() <= starts[split.val].min()


def test_the_fallback_never_takes_all_of_a_short_episodes_training_windows(stores):
    """An episode whose last windows overlap all its others' chunks trains whole instead: the
    fallback must not leave a store with nothing to train on."""
    st = Store.open(stores["short"])
    split = validation_split(st, 0.2)
    assert split.rule == "windows"
    assert len(split.train) == st.n_samples and len(split.val) == 0
    assert set(st.sample_episode[split.train]) == set(range(st.n_episodes))


def test_early_stopping_stops_before_the_cap_and_keeps_the_best(stores, tmp_path):
    cfg = TrainConfig(steps=5000, batch_size=8, warmup=5, lr=3e-3, policy=TINY, seed=1,
                      checkpoint_every=5000, patience=2, val_every=10, val_samples=32)
    res = train(stores["many"], tmp_path / "m", config=cfg)
    assert res.stopped_early and res.step < cfg.steps
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    hist = meta["val"]["history"]
    assert res.step == hist[-1][0] and len(hist) >= 3
    best = min(hist, key=lambda h: h[1])
    assert res.best_step == best[0] and res.val_loss == best[1]
    assert all(h[1] >= best[1] for h in hist if h[0] > best[0])  # the patience ran out
    assert res.validation["rule"] == "episodes"
    # the kept parameters are the best check's, not the last step's
    policy, _, _ = load_policy(tmp_path / "m")
    from safetensors.torch import load_file
    last = load_file(str(tmp_path / "m" / meta["files"]["model"]))
    if res.best_step != res.step:
        assert any(not torch.equal(v, last[k]) for k, v in policy.state_dict().items())
    # a stopped run run again trains no further
    again = train(stores["many"], tmp_path / "m", config=cfg)
    assert again.step == res.step and again.stopped_early
    assert np.isfinite(evaluate(tmp_path / "m", stores["heldout"], n_samples=8,
                                k_samples=2).es_shared)


def test_training_on_a_single_episode_names_the_fallback(stores, tmp_path, caplog):
    cfg = TrainConfig(steps=30, batch_size=8, warmup=2, policy=TINY, seed=0,
                      checkpoint_every=30, patience=50, val_every=10, val_samples=16)
    with caplog.at_level(logging.WARNING):
        res = train(stores["one"], tmp_path / "m", config=cfg)
    assert res.validation["rule"] == "windows" and not res.stopped_early and res.step == 30
    assert any("holding out the last" in r.getMessage() for r in caplog.records)
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["val"]["rule"] == "windows"
    n_train = len(ChunkSource(Store.open(stores["one"]),
                              validation_split(Store.open(stores["one"])).train))
    assert meta["sampler"]["sizes"][0] == n_train  # the robot stream trains on the rest only
    assert replace(cfg, patience=0).patience == 0


def test_the_fallback_split_refits_on_every_window_to_the_kept_step(stores, tmp_path):
    """The fallback holds out each episode's end, so validation only chooses the step: the kept
    policy is a second run on every window, stopped there, and it is what loads."""
    from safetensors.torch import load_file

    st = Store.open(stores["one"])
    cfg = TrainConfig(steps=400, batch_size=8, warmup=2, policy=TINY, seed=0,
                      checkpoint_every=400, patience=2, val_every=10, val_samples=16)
    seen: list = []
    res = train(stores["one"], tmp_path / "m", config=cfg,
                on_step=lambda step, loss, lr: seen.append(step),
                on_refit=lambda steps: seen.append(("refit", steps)))
    assert res.validation["rule"] == "windows" and res.best_step is not None
    assert res.refit_step == res.best_step
    # progress: the run's steps, then the refit announced and its steps counted from 1
    at = seen.index(("refit", res.best_step))
    assert seen[:at] == list(range(1, res.step + 1))
    assert seen[at + 1:] == list(range(1, res.best_step + 1))
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["val"]["refit"] == {"dir": "refit", "step": res.best_step}
    refit = json.loads((tmp_path / "m" / "refit" / "model.json").read_text())
    assert refit["step"] == res.best_step and "val" not in refit
    assert refit["train"]["patience"] == 0 and refit["train"]["steps"] == cfg.steps
    # every window, the held-out ends included: the refit's robot stream is the whole store
    assert refit["sampler"]["sizes"][0] == st.n_samples > res.validation["train_samples"]
    policy, _, loaded_meta = load_policy(tmp_path / "m")
    assert loaded_meta["val"]["refit"]["step"] == res.best_step
    alone, _, _ = load_policy(tmp_path / "m" / "refit")
    best = load_file(str(tmp_path / "m" / meta["files"]["best"]))
    got = policy.state_dict()
    assert all(torch.equal(v, alone.state_dict()[k]) for k, v in got.items())
    assert any(not torch.equal(v, best[k]) for k, v in got.items())
    # a model.json that points the refit elsewhere is refused, naming the file
    path = tmp_path / "m" / "model.json"
    path.write_text(json.dumps({**meta, "val": {**meta["val"], "refit": {"dir": "../off"}}}))
    with pytest.raises(InputError, match="val.refit"):
        load_policy(tmp_path / "m")
    path.write_text(json.dumps(meta))
    # run again: nothing is trained again
    stamp = (tmp_path / "m" / "refit" / "model.json").stat().st_mtime_ns
    again = train(stores["one"], tmp_path / "m", config=cfg)
    assert again.refit_step == res.best_step and again.step == res.step
    assert (tmp_path / "m" / "refit" / "model.json").stat().st_mtime_ns == stamp
    # the validated run's own parameters, asked for (the flywheel scores its held-out windows)
    own, _, _ = load_policy(tmp_path / "m", refit=False)
    assert all(torch.equal(v, best[k]) for k, v in own.state_dict().items())
    # without the refit, the best check's parameters are kept
    off = train(stores["one"], tmp_path / "off", config=replace(cfg, refit="never"))
    assert off.refit_step is None and not (tmp_path / "off" / "refit").exists()
    kept, _, _ = load_policy(tmp_path / "off")
    assert all(torch.equal(v, best[k]) for k, v in kept.state_dict().items())
    # whole held-out episodes: refit by default (they are training data the run never saw),
    # not under "fallback"
    many = train(stores["many"], tmp_path / "many", config=cfg)
    assert many.validation["rule"] == "episodes" and many.refit_step == many.best_step
    again = json.loads((tmp_path / "many" / "refit" / "model.json").read_text())
    assert again["sampler"]["sizes"][0] == Store.open(stores["many"]).n_samples
    assert again["sampler"]["sizes"][0] > many.validation["train_samples"]
    only = train(stores["many"], tmp_path / "only", config=replace(cfg, refit="fallback"))
    assert only.refit_step is None and not (tmp_path / "only" / "refit").exists()
    assert only.best_step == many.best_step  # the same validated run
    with pytest.raises(SimdexError, match="refit must be one of"):
        replace(cfg, refit=True)


def test_a_model_json_of_the_refit_flag_reads_as_its_rule():
    """refit was a flag for the fallback split alone: True reads as "fallback", False as
    "never", so those runs resume as what they were."""
    d = TrainConfig(policy=TINY).to_dict()
    assert TrainConfig.from_dict({**d, "refit": True}).refit == "fallback"
    assert TrainConfig.from_dict({**d, "refit": False}).refit == "never"
    assert TrainConfig.from_dict(d).refit == "always" == TrainConfig().refit


def test_cli_train_reports_the_refit(stores, tmp_path, capsys):
    from simdex.cli import main

    args = ["train", "--robot", str(stores["one"]), "--out", str(tmp_path / "rf"), "--steps",
            "40", "--batch-size", "4", "--patience", "2", "--val-every", "10"]
    assert main(args + ["--json"]) == 0
    said = json.loads(capsys.readouterr().out)
    assert said["validation"]["rule"] == "windows" and said["refit_step"] == said["best_step"]
    assert (tmp_path / "rf" / "refit" / "model.json").exists()
    assert main(args) == 0  # run again: nothing more to train, the same report
    assert f"refit on every window to step {said['best_step']}" in capsys.readouterr().out
