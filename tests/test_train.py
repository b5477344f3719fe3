"""Co-training: masked flow matching, the two streams, checkpoints and resume, eval.

Stores are real (``write_shard`` + ``assemble``, real MiniLM embeddings) built from synthetic
episodes with smooth random motions; training is real torch on CPU, a few steps.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from simdex.cascade.mine import publish_run
from simdex.errors import InputError, SimdexError
from simdex.layout import ACTION_DIM, HORIZON, ROBOT_DIM, SHARED_DIM, delta_slice, finger_slice
from simdex.store import LEFT, RIGHT, EpisodeRecord, Store, assemble, write_sealed, write_shard
from simdex.train.data import (
    HUMAN_STREAM,
    ROBOT_STREAM,
    ChunkDataset,
    ChunkSource,
    NormStats,
    StreamSampler,
    load_mined,
)
from simdex.train.evaluate import evaluate, evaluate_policy
from simdex.train.flow import interpolate, masked_mse, sample_chunk, sample_tau
from simdex.train.loop import TrainConfig, load_policy, train
from simdex.train.model import PolicyConfig, build_policy

torch.set_num_threads(1)  # two shared cores; one thread avoids oversubscription
ROBOT_JOINTS = 20          # robot-specific dims this synthetic robot has; the rest are masked
TINY = PolicyConfig(d_model=64, n_layers=2, n_heads=4, d_ff=128)


def _smooth(rng: np.random.Generator, n: int, dims: int, scale: float) -> np.ndarray:
    """Sums of three random sinusoids per dim: (n, dims) float32."""
    t = np.arange(n)[:, None] / 30.0
    out = np.zeros((n, dims))
    for _ in range(3):
        f, ph = rng.uniform(0.2, 1.0, dims), rng.uniform(0, 2 * np.pi, dims)
        out += rng.normal(0, scale, dims) * np.sin(2 * np.pi * f * t + ph)
    return out.astype(np.float32)


def _episode(rng: np.random.Generator, i: int, n: int, robot: bool, task: str) -> EpisodeRecord:
    action = _smooth(rng, n, SHARED_DIM, 0.05)
    action[-1, delta_slice(0)] = action[-1, delta_slice(1)] = 0.0
    valid = np.full(n, LEFT | RIGHT, dtype=np.uint8)
    if not robot and i % 2:
        valid[n // 3: n // 2] = RIGHT  # the left hand drops out for a while
    wrist = np.tile(np.eye(3, 4, dtype=np.float32), (n, 2, 1, 1))
    wrist[:, 0, 2, 2] = -1.0  # the left hand lives in the mirror image (improper rotation)
    rec = EpisodeRecord(path=f"ep{i}.hdf5", task=task, instruction=f"{task} the object",
                        session="s0", action=action, valid=valid, wrist=wrist)
    if robot:
        rec.robot = np.zeros((n, ROBOT_DIM), dtype=np.float32)
        rec.robot[:, :ROBOT_JOINTS] = _smooth(rng, n, ROBOT_JOINTS, 0.5) + 1.0
        rec.mask = np.ones((n, ACTION_DIM), dtype=bool)
        rec.mask[:, SHARED_DIM + ROBOT_JOINTS:] = False
        rec.mask[:, finger_slice(0, 4)] = rec.mask[:, finger_slice(1, 4)] = False  # no little
        rec.mask[-1, delta_slice(0)] = rec.mask[-1, delta_slice(1)] = False
    return rec


def _store(root: Path, name: str, kind: str, n_eps: int, n: int, seed: int,
           videos: dict[int, str] | None = None) -> Path:
    rng = np.random.default_rng(seed)
    tasks = ("pour", "stack")
    recs = [_episode(rng, i, n, kind == "robot", tasks[i % 2]) for i in range(n_eps)]
    for i, video in (videos or {}).items():
        recs[i].video = video
    shard = root / f"{name}-shard"
    write_shard(shard, recs, [], robot=kind == "robot")
    assemble(root / name, [shard], kind, {}, {}, str(root))
    return root / name


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("train")
    paths = {"robot": _store(root, "robot", "robot", 3, 45, 0),
             "heldout": _store(root, "heldout", "robot", 2, 45, 1),
             "pool": _store(root, "pool", "pool", 4, 50, 2)}
    run = root / "run"
    # a finished run (readers verify it) whose last row names no sample of the pool
    publish_run(run, {"mined.parquet": pa.table({
        "episode": pa.array([0, 1, 1, 3, 7], pa.int32()),
        "start_frame": pa.array([0, 5, 12, 19, 0], pa.int64()),
        "best_rank": [0, 1, 2, 3, 4], "n_anchors": [1] * 5,
        "score": [0.9, 0.8, 0.7, 0.6, 0.5]})},
        {"format": "simdex-run", "version": 1, "kind": "random", "counts": {"mined": 5},
         "inputs": {"pool": {"path": str(paths["pool"])}}})
    paths["run"] = run
    return paths


# -- flow matching -----------------------------------------------------------------------------

def test_loss_matches_hand_computation_and_masked_dims_get_zero_gradient():
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(2, 3, 4, generator=g, requires_grad=True)
    target = torch.randn(2, 3, 4, generator=g)
    mask = torch.rand(2, 3, 4, generator=g) > 0.5
    target_bad = target.masked_fill(~mask, float("inf"))  # placeholders must not matter
    loss = masked_mse(pred, target_bad, mask)
    p, t, m = pred.detach().numpy(), target.numpy(), mask.numpy()
    hand = sum((p[i] - t[i]) ** 2 for i in np.ndindex(m.shape) if m[i]) / m.sum()
    assert loss.item() == pytest.approx(hand, rel=1e-6)
    loss.backward()
    assert torch.all(pred.grad[~mask] == 0)
    assert torch.all(pred.grad[mask] != 0)


def test_all_masked_batch_gives_zero_loss_and_finite_gradients():
    pred = torch.randn(2, HORIZON, ACTION_DIM, requires_grad=True)
    loss = masked_mse(pred, torch.randn(2, HORIZON, ACTION_DIM),
                      torch.zeros(2, HORIZON, ACTION_DIM, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and torch.all(pred.grad == 0)


def test_tau_distribution_and_interpolation():
    tau = sample_tau(200_000, torch.Generator().manual_seed(1))
    assert tau.min() >= 0.001 and tau.max() <= 1.0
    assert tau.mean().item() == pytest.approx(0.001 + 0.999 * 0.6, abs=3e-3)  # Beta(1.5,1): 3/5
    a, eps = torch.randn(3, 2, 2), torch.randn(3, 2, 2)
    x, u = interpolate(a, eps, torch.tensor([0.0, 0.5, 1.0]))
    assert torch.allclose(x[0], a[0]) and torch.allclose(x[2], eps[2])
    assert torch.allclose(u, eps - a)


def test_euler_sampler_integrates_a_known_field():
    class ToTarget:  # velocity eps - a for a fixed a: the exact flow ends at a
        def velocity(self, x, tau, obs):
            return (x - self.a) / tau[:, None, None]

    pol = ToTarget()
    pol.a = torch.full((2, 3, 4), 0.7)
    out = sample_chunk(pol, None, (2, 3, 4), torch.Generator().manual_seed(0))
    assert torch.allclose(out, pol.a, atol=1e-5)


def test_human_batch_gives_robot_dims_exactly_zero_gradient(data):
    """End to end: on human samples the 46 robot dims are masked, so the output head's rows for
    them get exactly zero gradient, and the rows of valid dims do not."""
    from simdex.train.flow import flow_loss
    from simdex.train.loop import batch_tensors

    src = ChunkSource(Store.open(data["pool"]))
    actions, mask, obs = batch_tensors(src.gather(np.arange(6)), NormStats.compute([src]))
    torch.manual_seed(0)
    policy = build_policy(TINY)
    flow_loss(policy, actions, mask, obs, torch.Generator().manual_seed(3)).backward()
    w, b = policy.head.weight.grad, policy.head.bias.grad  # (88, d), (88,)
    assert torch.all(w[SHARED_DIM:] == 0) and torch.all(b[SHARED_DIM:] == 0)
    assert torch.all(b[:SHARED_DIM] != 0)


# -- data ---------------------------------------------------------------------------------------

def test_robot_and_human_items(data):
    robot = ChunkSource(Store.open(data["robot"]))
    pool, samples = load_mined(data["run"])
    human = ChunkSource(pool, samples)
    assert len(samples) == 4  # the row naming episode 7 of a 4-episode pool is skipped
    r = robot.gather(np.array([0, 5]))
    assert r.actions.shape == (2, HORIZON, ACTION_DIM) and r.lang.shape == (2, 384)
    st = robot.store
    np.testing.assert_array_equal(r.actions[1, :, SHARED_DIM:],
                                  np.where(st.mask[5:35, SHARED_DIM:], st.robot[5:35], 0))
    assert r.mask[:, :, SHARED_DIM + ROBOT_JOINTS:].sum() == 0
    assert r.state_mask[:, SHARED_DIM].all()
    # the state's wrist deltas are the last motion d_{t-1}, never the target's row 0 (d_t),
    # and masked at an episode's first frame
    assert not r.state_mask[0, delta_slice(1)].any()
    np.testing.assert_array_equal(r.state[1, delta_slice(1)], st.action[4, delta_slice(1)])
    assert not np.array_equal(r.state[1, delta_slice(1)], r.actions[1, 0, delta_slice(1)])
    assert (r.source == ROBOT_STREAM).all()
    h = human.gather(np.arange(len(human)))
    assert (h.source == HUMAN_STREAM).all()
    assert not h.mask[:, :, SHARED_DIM:].any() and not h.actions[:, :, SHARED_DIM:].any()
    assert not h.mask.all(axis=(0, 1))[delta_slice(0)].any()  # episode 1 loses its left hand
    item = ChunkDataset(human)[0]
    assert item["actions"].shape == (HORIZON, ACTION_DIM) and item["mask"].dtype == bool


def test_human_windows_played_slower(data):
    """Playback r: chunk step k is frame t + k/r (poses interpolated, motion divided by r)."""
    from simdex.layout import tips_slice

    pool, samples = load_mined(data["run"])
    same, slow = ChunkSource(pool, samples), ChunkSource(pool, samples, playback=1.0)
    a, b = same.gather(np.arange(len(samples))), slow.gather(np.arange(len(samples)))
    np.testing.assert_array_equal(a.actions, b.actions)  # 1 is today's reading, bit for bit
    r = 2.5
    b = ChunkSource(pool, samples, playback=r).gather(np.array([0]))
    t0 = int(pool.sample_start[samples[0]])
    act = np.asarray(pool.action, np.float32)
    for k in (0, 1, 7, 29):
        t = t0 + k / r
        lo, w = int(np.floor(t)), t - np.floor(t)
        want = (1 - w) * act[lo, tips_slice(1)] + w * act[lo + 1, tips_slice(1)]
        np.testing.assert_allclose(b.actions[0, k, tips_slice(1)], want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b.actions[0, k, delta_slice(1)], act[lo, delta_slice(1)] / r,
                                   rtol=1e-5, atol=1e-7)
    assert t0 + 29 / r < t0 + HORIZON  # the slowed chunk stays inside the sample's frames
    np.testing.assert_array_equal(b.state[0, tips_slice(1)], a.state[0, tips_slice(1)])
    for bad in (0.5, float("nan"), float("inf")):
        with pytest.raises(SimdexError, match="playback"):
            ChunkSource(pool, samples, playback=bad)


def test_human_playback_follows_the_robot_stores_speed_ratio(data, tmp_path):
    import shutil

    from simdex.train.loop import human_playback

    robot = Store.open(data["robot"])
    assert human_playback(robot, TrainConfig()) == 1.0  # no alignment: its own pace
    assert human_playback(robot, TrainConfig(human_playback=3.0)) == 3.0
    aligned = tmp_path / "aligned"
    shutil.copytree(data["robot"], aligned)
    m = json.loads((aligned / "manifest.json").read_text())
    write_sealed(aligned / "manifest.json", {**m, "alignment": {"speed_ratio": 3.9}})
    assert human_playback(Store.open(aligned), TrainConfig()) == 3.9
    write_sealed(aligned / "manifest.json", {**m, "alignment": {"speed_ratio": 0.6}})
    assert human_playback(Store.open(aligned), TrainConfig()) == 1.0  # never sped up
    for bad in ("fast", 0.5, True):
        with pytest.raises(SimdexError, match="human_playback"):
            TrainConfig(human_playback=bad)
    # the resolved rate is an input of the model: a run resumed at another rate is refused
    out = tmp_path / "m"
    cfg = TrainConfig(steps=4, batch_size=8, policy=TINY, checkpoint_every=2)
    train(data["robot"], out, human=data["run"], config=cfg)
    assert json.loads((out / "model.json").read_text())["inputs"]["human_playback"] == 1.0
    with pytest.raises(SimdexError, match="human_playback"):
        train(data["robot"], out, human=data["run"],
              config=replace(cfg, steps=6, human_playback=2.0))


def test_norm_stats_use_valid_entries_only(data):
    robot = ChunkSource(Store.open(data["robot"]))
    norm = NormStats.compute([robot])
    covered = np.concatenate([np.arange(e * 45, e * 45 + 44) for e in range(3)])  # chunk rows
    col = SHARED_DIM + 3
    assert norm.mean[col] == pytest.approx(float(robot.store.robot[covered, 3].mean()), rel=1e-5)
    assert norm.mean[-1] == 0.0 and norm.std[-1] == 1.0 and norm.count[-1] == 0
    pool = Store.open(data["pool"])
    pnorm = NormStats.compute([ChunkSource(pool)])
    rows = np.concatenate([np.arange(e * 50, e * 50 + 49) for e in range(4)])
    rows = rows[(pool.valid[rows] & LEFT) > 0]  # the left hand's dropped frames do not count
    left = pool.action[rows, 0].astype(np.float64)
    assert pnorm.count[0] == len(rows) < 4 * 49
    assert pnorm.mean[0] == pytest.approx(left.mean(), rel=1e-4)
    assert pnorm.std[0] == pytest.approx(left.std(), rel=1e-3)
    x = norm.normalize(np.ones((2, ACTION_DIM), np.float32), np.zeros((2, ACTION_DIM), bool))
    assert not x.any()
    assert NormStats.from_dict(json.loads(json.dumps(norm.to_dict()))).mean.tobytes() == \
        norm.mean.tobytes()


def test_sampler_weights_and_resume():
    s = StreamSampler([100, 7], [1.0, 3.0], seed=5)
    counts = np.zeros(2)
    for _ in range(50):
        counts += [len(i) for i in s.next_indices(32)]
    assert counts[1] / counts.sum() == pytest.approx(0.75, abs=0.05)
    a = StreamSampler([10, 7], [1.0, 1.0], seed=2)
    for _ in range(4):
        a.next_indices(6)
    b = StreamSampler([10, 7], [1.0, 1.0], seed=2)
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    for _ in range(5):
        assert all(np.array_equal(x, y) for x, y in zip(a.next_indices(6), b.next_indices(6),
                                                          strict=True))
    only_robot = StreamSampler([10, 0], [1.0, 1.0], seed=0)
    assert len(only_robot.next_indices(8)[1]) == 0


# -- training, resume, eval -------------------------------------------------------------------

def _cfg(**kw) -> TrainConfig:
    base = TrainConfig(steps=6, batch_size=8, warmup=2, lr=1e-3, checkpoint_every=2,
                       policy=TINY, seed=3)
    return replace(base, **kw)


def test_resume_is_bitwise_identical(data, tmp_path):
    whole = train(data["robot"], tmp_path / "whole", human=data["run"], config=_cfg())
    assert whole.step == 6

    def crash(step, loss, lr):
        if step == 3:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        train(data["robot"], tmp_path / "cut", human=data["run"], config=_cfg(), on_step=crash)
    assert json.loads((tmp_path / "cut" / "model.json").read_text())["step"] == 2
    train(data["robot"], tmp_path / "cut", human=data["run"], config=_cfg())
    p1, _, m1 = load_policy(tmp_path / "whole")
    p2, _, m2 = load_policy(tmp_path / "cut")
    for (k, v1), v2 in zip(p1.state_dict().items(), p2.state_dict().values(), strict=True):
        assert torch.equal(v1, v2), k
    assert m1["sampler"] == m2["sampler"] and m2["inputs"]["pool"] == str(data["pool"].resolve())

    def interrupt(step, loss, lr):  # Ctrl-C saves a checkpoint at the step reached
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(data["robot"], tmp_path / "ctrl-c", human=data["run"], config=_cfg(),
              on_step=interrupt)
    assert json.loads((tmp_path / "ctrl-c" / "model.json").read_text())["step"] == 3
    train(data["robot"], tmp_path / "ctrl-c", human=data["run"], config=_cfg())
    p3, _, _ = load_policy(tmp_path / "ctrl-c")
    assert all(torch.equal(a, b) for a, b in zip(p1.state_dict().values(),
                                                 p3.state_dict().values(), strict=True))
    with pytest.raises(ValueError, match="batch_size"):
        train(data["robot"], tmp_path / "cut", human=data["run"], config=_cfg(batch_size=4))


def test_dropout_trains_resumes_and_is_off_when_sampling(data, tmp_path):
    with pytest.raises(SimdexError, match="dropout"):
        PolicyConfig(dropout=1.0)
    drop = _cfg(policy=replace(TINY, dropout=0.3))
    whole = train(data["robot"], tmp_path / "whole", human=data["run"], config=drop)
    plain = train(data["robot"], tmp_path / "plain", human=data["run"], config=_cfg())
    p1, norm, meta = load_policy(whole.model)
    p0, _, _ = load_policy(plain.model)
    assert meta["policy"]["dropout"] == 0.3
    # the masks changed the training: other parameters than the same run without dropout
    assert any(not torch.equal(a, b) for a, b in zip(p1.state_dict().values(),
                                                     p0.state_dict().values(), strict=True))

    # killed mid-run and resumed: the masks are drawn per step, so the same parameters
    def crash(step, loss, lr):
        if step == 3:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        train(data["robot"], tmp_path / "cut", human=data["run"], config=drop, on_step=crash)
    train(data["robot"], tmp_path / "cut", human=data["run"], config=drop)
    p2, _, _ = load_policy(tmp_path / "cut")
    assert all(torch.equal(a, b) for a, b in zip(p1.state_dict().values(),
                                                 p2.state_dict().values(), strict=True))
    # loaded for sampling, the policy is in eval mode: the same input, the same velocity
    src = ChunkSource(Store.open(data["robot"]))
    from simdex.train.loop import batch_tensors

    actions, _, obs = batch_tensors(src.gather(np.arange(4)), norm)
    tau = torch.full((4,), 0.5)
    with torch.no_grad():
        assert torch.equal(p1.velocity(actions, tau, obs), p1.velocity(actions, tau, obs))
        p1.train(True)  # while training the masks differ from call to call
        assert not torch.equal(p1.velocity(actions, tau, obs), p1.velocity(actions, tau, obs))


def test_a_run_saved_before_a_setting_existed_resumes(data, tmp_path):
    """A model.json written before ``PolicyConfig.dropout`` existed (no such key) resumes
    under today's config, whose dropout is that default."""
    out = tmp_path / "old"
    train(data["robot"], out, human=data["run"], config=_cfg(steps=2))
    meta = json.loads((out / "model.json").read_text())
    for d in (meta["policy"], meta["train"]["policy"]):
        del d["dropout"]
    (out / "model.json").write_text(json.dumps(meta))
    assert train(data["robot"], out, human=data["run"], config=_cfg(steps=4)).step == 4
    with pytest.raises(SimdexError, match="policy"):
        train(data["robot"], out, human=data["run"],
              config=_cfg(steps=6, policy=replace(TINY, dropout=0.1)))


def test_ema_is_kept_resumed_and_sampled(data, tmp_path):
    from safetensors.torch import load_file

    from simdex.train.loop import ema_decay

    # the decay warms up (TensorFlow's rule) and is capped by the setting
    assert ema_decay(0, _cfg(ema=0.99)) == pytest.approx(0.1)
    assert ema_decay(10_000, _cfg(ema=0.99)) == 0.99
    with pytest.raises(ValueError, match="ema"):
        _cfg(ema=1.0)
    off = train(data["robot"], tmp_path / "off", human=data["run"], config=_cfg())
    meta = json.loads((off.model / "model.json").read_text())
    assert "ema" not in meta["files"]
    # a decay of ~0 averages nothing: the average is the parameters themselves
    near = train(data["robot"], tmp_path / "near", human=data["run"], config=_cfg(ema=1e-9))
    meta = json.loads((near.model / "model.json").read_text())
    raw, avg = (load_file(str(near.model / meta["files"][k])) for k in ("model", "ema"))
    assert all(torch.allclose(raw[k], avg[k], atol=1e-6) for k in raw)
    # a real decay lags the parameters, and the average is what load_policy returns
    on = train(data["robot"], tmp_path / "on", human=data["run"], config=_cfg(ema=0.9))
    meta = json.loads((on.model / "model.json").read_text())
    raw, avg = (load_file(str(on.model / meta["files"][k])) for k in ("model", "ema"))
    assert any(not torch.allclose(raw[k], avg[k]) for k in raw)
    policy, _, _ = load_policy(on.model)
    assert all(torch.equal(v, avg[k]) for k, v in policy.state_dict().items())

    # killed mid-run and resumed: the same average as an uninterrupted run
    def crash(step, loss, lr):
        if step == 3:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        train(data["robot"], tmp_path / "cut", human=data["run"], config=_cfg(ema=0.9),
              on_step=crash)
    train(data["robot"], tmp_path / "cut", human=data["run"], config=_cfg(ema=0.9))
    p2, _, _ = load_policy(tmp_path / "cut")
    assert all(torch.equal(v, p2.state_dict()[k]) for k, v in policy.state_dict().items())


def test_training_reduces_loss_and_eval_error(data, tmp_path):
    cfg = _cfg(steps=150, batch_size=16, warmup=10, checkpoint_every=1000, human_weight=0.5)
    losses: list[float] = []
    res = train(data["robot"], tmp_path / "m", human=data["run"], config=cfg,
                on_step=lambda s, loss, lr: losses.append(loss))
    assert np.mean(losses[-20:]) < 0.7 * np.mean(losses[:10])
    after = evaluate(tmp_path / "m", data["heldout"], n_samples=16, seed=0)
    assert after == evaluate(tmp_path / "m", data["heldout"], n_samples=16, seed=0)  # seeded
    _, norm, _ = load_policy(tmp_path / "m")
    torch.manual_seed(cfg.seed)
    before = evaluate_policy(build_policy(TINY).eval(), norm,
                             ChunkSource(Store.open(data["heldout"])), n_samples=16, seed=0)
    for r in (before, after):
        assert all(np.isfinite(v) for v in (r.mse_all, r.mse_shared, r.mse_all_norm,
                                            r.mse_shared_norm))
    assert after.mse_all_norm < before.mse_all_norm
    assert after.mse_shared < before.mse_shared
    assert after.n_entries_shared < after.n_entries_all
    assert res.steps_per_s > 0


def test_patched_action_tokens_train_save_and_load(data, tmp_path):
    """``patch`` consecutive timesteps share one token: a shorter sequence, the same chunk."""
    with pytest.raises(SimdexError, match="patch must divide the horizon"):
        PolicyConfig(patch=7)
    # model.json files written before patches existed read as one timestep per token
    old = {k: v for k, v in TINY.to_dict().items() if k != "patch"}
    assert PolicyConfig.from_dict(old).patch == 1
    one, three = build_policy(TINY), build_policy(replace(TINY, patch=3))
    assert one.pos.shape == (HORIZON, TINY.d_model)
    assert three.pos.shape == (HORIZON // 3, TINY.d_model)
    assert three.action_in.in_features == 3 * ACTION_DIM
    cfg = _cfg(steps=120, batch_size=16, warmup=10, checkpoint_every=1000,
               policy=replace(TINY, patch=3))
    losses: list[float] = []
    train(data["robot"], tmp_path / "m", human=data["run"], config=cfg,
          on_step=lambda s, loss, lr: losses.append(loss))
    assert np.mean(losses[-20:]) < 0.7 * np.mean(losses[:10])
    policy, _, meta = load_policy(tmp_path / "m")
    assert meta["policy"]["patch"] == 3 and policy.pos.shape[0] == HORIZON // 3
    res = evaluate(tmp_path / "m", data["heldout"], n_samples=8, seed=0)
    assert np.isfinite(res.mse_all) and np.isfinite(res.mse_shared)


def test_a_model_json_with_unusable_policy_settings_names_the_file(data, tmp_path):
    """A hand-edited or foreign model.json fails on load with its path and the field, not
    deep inside torch."""
    for bad, field in (({"d_model": 50}, "d_model"), ({"d_model": "64"}, "d_model"),
                       ({"n_layers": 0}, "n_layers"), ({"patch": 7}, "patch"),
                       ({"image": "yes"}, "image")):
        with pytest.raises(SimdexError, match=field):
            PolicyConfig(**{**TINY.to_dict(), **bad})
    cfg = _cfg(steps=4, batch_size=8, warmup=1, checkpoint_every=4)
    train(data["robot"], tmp_path / "m", config=cfg)
    path = tmp_path / "m" / "model.json"
    meta = json.loads(path.read_text())
    assert load_policy(tmp_path / "m")[2]["policy"] == meta["policy"]
    for policy, says in (({**meta["policy"], "patch": 7}, "patch must divide"),
                         ({**meta["policy"], "n_heads": -1}, "n_heads"),
                         ("big", "unusable policy settings"), (None, "unusable policy")):
        path.write_text(json.dumps({**meta, "policy": policy}))
        with pytest.raises(InputError, match=says) as e:
            load_policy(tmp_path / "m")
        assert e.value.path == str(path)
    path.write_text(json.dumps({k: v for k, v in meta.items() if k != "policy"}))
    with pytest.raises(InputError, match="no policy settings"):
        load_policy(tmp_path / "m")


def test_camera_frames_are_optional_features(data, tmp_path):
    import cv2

    writer = cv2.VideoWriter(str(tmp_path / "ep0.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30,
                             (48, 48))
    for i in range(45):  # brightness 5 * frame index, so a frame read can be told apart
        writer.write(np.full((48, 48, 3), 5 * i, np.uint8))
    writer.release()
    store = Store.open(_store(tmp_path, "cam", "robot", 2, 45, 4, videos={0: "ep0.mp4"}))
    src = ChunkSource(store, images=True, image_size=16)
    b = src.gather(np.array([0, 10, 14, 15]))  # episode 0 frames 0, 10, 14; episode 1 frame 0
    assert b.image.shape == (4, 3, 16, 16) and b.image.dtype == np.uint8
    assert b.image_valid.tolist() == [True, True, True, False] and not b.image[3].any()
    np.testing.assert_allclose(b.image[:3].mean(axis=(1, 2, 3)), [0, 50, 70], atol=12)
    assert ChunkSource(store).gather(np.array([0])).image is None  # off by default
    cfg = _cfg(steps=2, images=True, policy=replace(TINY, image_size=16))
    train(tmp_path / "cam", tmp_path / "m", config=cfg)
    policy, _, meta = load_policy(tmp_path / "m")
    assert meta["policy"]["image"] and policy.image_in is not None
    r = evaluate(tmp_path / "m", tmp_path / "cam", n_samples=4)
    assert np.isfinite(r.mse_all)


def test_cli_train_then_eval(data, tmp_path, capsys):
    from simdex.cli import main

    out = tmp_path / "cli-model"
    assert main(["train", "--robot", str(data["robot"]), "--human", str(data["run"]),
                 "--out", str(out), "--steps", "3", "--batch-size", "4", "--human-weight", "2",
                 "--seed", "1", "--ema", "0.9", "--human-playback", "1.5", "--patch", "3"]) == 0
    meta = json.loads((out / "model.json").read_text())
    assert meta["step"] == 3 and meta["train"]["human_weight"] == 2.0
    assert meta["policy"]["patch"] == 3
    assert meta["train"]["human_playback"] == meta["inputs"]["human_playback"] == 1.5
    assert meta["train"]["ema"] == 0.9 and "ema" in meta["files"]
    assert meta["train"]["refit"] == "always"  # the default
    capsys.readouterr()
    assert main(["eval", "--model", str(out), "--robot", str(data["heldout"]), "--json",
                 "--samples", "4"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n_samples"] == 4 and np.isfinite(result["mse_shared"])
    assert main(["train", "--robot", str(data["pool"]), "--out", str(tmp_path / "x")]) == 2
    assert main(["train", "--robot", str(data["robot"]), "--out", str(tmp_path / "z"),
                 "--patch", "7"]) == 2  # 7 does not divide the 30-step horizon
    assert main(["train", "--robot", str(data["robot"]), "--out", str(tmp_path / "nr"),
                 "--steps", "2", "--batch-size", "4", "--no-refit"]) == 0
    assert json.loads((tmp_path / "nr" / "model.json").read_text())["train"]["refit"] == "never"
    with pytest.raises(SystemExit):  # argparse refuses a rate below 1
        main(["train", "--robot", str(data["robot"]), "--out", str(tmp_path / "y"),
              "--human-playback", "0.5"])


def test_every_arm_of_a_comparison_shares_the_robot_statistics(data, tmp_path):
    from dataclasses import replace

    from simdex.errors import SimdexError

    cfg = replace(_cfg(), steps=1)
    _, n_robot, _ = load_policy(train(data["robot"], tmp_path / "r", config=cfg).model)
    _, n_mixed, _ = load_policy(train(data["robot"], tmp_path / "m", human=data["run"],
                                      config=cfg).model)
    assert np.array_equal(n_robot.mean, n_mixed.mean) and np.array_equal(n_robot.std,
                                                                          n_mixed.std)
    pooled = replace(cfg, norm="pooled")
    _, n_pooled, _ = load_policy(train(data["robot"], tmp_path / "p", human=data["run"],
                                       config=pooled).model)
    assert not np.array_equal(n_pooled.mean[:SHARED_DIM], n_robot.mean[:SHARED_DIM])
    with pytest.raises(SimdexError):
        replace(cfg, norm="arm")


def test_trivial_baselines_are_scored_on_the_same_entries(data, tmp_path):
    from dataclasses import replace

    from simdex.train.data import MOTION_DIMS, ChunkSource
    from simdex.train.evaluate import evaluate
    from simdex.train.loop import open_robot

    model = train(data["robot"], tmp_path / "m", config=replace(_cfg(), steps=2)).model
    r = evaluate(model, data["heldout"], n_samples=None)
    _, norm, _ = load_policy(model)
    src = ChunkSource(open_robot(data["heldout"]))
    b = src.gather(np.arange(len(src)))
    m = b.mask[..., :SHARED_DIM]
    mean = (np.where(m, norm.mean[:SHARED_DIM] - b.actions[..., :SHARED_DIM], 0) ** 2).sum()
    held = np.where(MOTION_DIMS, 0.0, b.state)  # the wrist still, the rest held
    hold = (np.where(m, held[:, None, :SHARED_DIM] - b.actions[..., :SHARED_DIM], 0) ** 2
            ).sum()
    assert r.baseline_mean_shared == pytest.approx(mean / m.sum(), rel=1e-5)
    assert r.baseline_hold_shared == pytest.approx(hold / m.sum(), rel=1e-5)
    assert np.isfinite([r.baseline_mean_all, r.baseline_hold_all]).all()


# -- the regression target: relative to the held state (issue 19) -----------------------------
def test_relative_target_round_trips_and_its_zero_is_the_held_state(data):
    from simdex.train.data import MOTION_DIMS, relative_chunk

    src = ChunkSource(Store.open(data["robot"]))
    b = src.gather(np.arange(len(src)))
    rel = NormStats.compute([src], target="relative")
    ab = NormStats.compute([src], target="absolute")
    assert rel.mean.tobytes() == ab.mean.tobytes()  # the state's statistics do not change
    for norm in (rel, ab):
        y, m = norm.encode_chunk(b.actions, b.mask, b.state, b.state_mask)
        back = norm.decode_chunk(y, b.state)
        assert np.allclose(np.where(m, back, 0), np.where(m, b.actions, 0), atol=1e-4)
    r, m = relative_chunk(b.actions, b.mask, b.state, b.state_mask)
    tips = slice(12, SHARED_DIM)  # fingertips: row 0 of the residual is exactly 0
    assert np.abs(np.where(m[:, 0, tips], r[:, 0, tips], 0)).max() == 0.0
    assert np.array_equal(r[..., MOTION_DIMS], np.where(m, b.actions, 0)[..., MOTION_DIMS])
    # the target's statistics are the residual's; a policy at the target mean holds the state
    assert rel.target_mean[SHARED_DIM + 3] == pytest.approx(
        float(r[..., SHARED_DIM + 3][m[..., SHARED_DIM + 3]].mean()), rel=1e-4, abs=1e-6)
    at_mean = rel.decode_chunk(np.zeros_like(y), b.state)
    keep = ~MOTION_DIMS & b.state_mask[0]
    assert np.allclose(at_mean[..., keep] - rel.target_mean[keep], b.state[:, None, keep],
                       atol=1e-5)
    # a state dim that is not valid leaves its entries out of a relative target
    sm = b.state_mask.copy()
    sm[:, SHARED_DIM] = False
    _, m2 = relative_chunk(b.actions, b.mask, b.state, sm)
    assert not m2[..., SHARED_DIM].any() and m2[..., :SHARED_DIM].sum() == m[..., :SHARED_DIM].sum()


def test_files_written_before_targets_read_as_absolute(data):
    norm = NormStats.compute([ChunkSource(Store.open(data["robot"]))], target="relative")
    old = {k: v for k, v in norm.to_dict().items() if k in ("mean", "std", "count")}
    back = NormStats.from_dict(old)
    assert back.target == "absolute" and back.target_std.tobytes() == norm.std.tobytes()
    again = NormStats.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert again.target == "relative"
    assert again.target_std.tobytes() == norm.target_std.tobytes()
    cfg = TrainConfig().to_dict()
    assert TrainConfig.from_dict(cfg).target == "relative"
    del cfg["target"]
    assert TrainConfig.from_dict(cfg).target == "absolute"
    with pytest.raises(Exception, match="target"):
        TrainConfig(target="delta")


def _drift_store(root: Path, name: str, seed: int) -> Path:
    """Robot episodes whose joints sit at a random offset and drift at a rate set by the task:
    the chunk relative to the held state is the same for every episode of a task."""
    rng = np.random.default_rng(seed)
    recs = []
    for i in range(6):
        task = ("pour", "stack")[i % 2]
        rec = _episode(rng, i, 60, True, task)
        rate = (0.03 if task == "pour" else -0.03) * np.arange(60)[:, None]
        rec.robot[:, :ROBOT_JOINTS] = rng.normal(0, 1.0, ROBOT_JOINTS) + rate
        rec.action[:, 12:] = 0.02 * rng.normal(size=SHARED_DIM - 12)  # still fingertips
        rec.action[:, :12] = 0.0
        recs.append(rec)
    write_shard(root / f"{name}-shard", recs, [], robot=True)
    assemble(root / name, [root / f"{name}-shard"], "robot", {}, {}, str(root))
    return root / name


def test_relative_target_beats_the_held_state_where_absolute_does_not(tmp_path):
    """Same data, steps and seed: the relative model starts at the held state and improves on
    it; the absolute one has to learn the identity first (the measured reason, issue 19)."""
    train_store, test_store = _drift_store(tmp_path, "tr", 0), _drift_store(tmp_path, "te", 1)
    scores = {}
    for target in ("relative", "absolute"):
        cfg = _cfg(steps=500, batch_size=32, warmup=20, checkpoint_every=1000, target=target)
        train(train_store, tmp_path / target, config=cfg)
        scores[target] = evaluate(tmp_path / target, test_store, n_samples=32, seed=0,
                                  k_samples=4)
    rel, ab = scores["relative"], scores["absolute"]
    assert rel.baseline_hold_all == ab.baseline_hold_all  # the same entries
    assert rel.mse_mean_all < rel.baseline_hold_all
    assert rel.mse_mean_all < ab.mse_mean_all
