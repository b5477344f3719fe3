"""Real LeRobot policies (ACT, diffusion) trained a few CPU steps on a simdex export with
``simdex.integrations.lerobot``: the 1:1 stream sampler over LeRobot's own dataset, and the
masked loss under which human rows give the 46 robot dims exactly zero gradient."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO_ID

from simdex.integrations.lerobot import HUMAN, ROBOT, export_columns, stream_sampler
from simdex.integrations.lerobot_train import (
    TrainConfig,
    make_policy_and_data,
    policy_loss,
    prepare,
    train,
)
from simdex.layout import SHARED_DIM

# Small networks: the point is the loss and the sampler, not the capacity.
TINY = {
    "act": {"dim_model": 64, "n_heads": 2, "dim_feedforward": 128, "n_encoder_layers": 1,
            "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 8},
    "diffusion": {"down_dims": (32, 64, 128), "diffusion_step_embed_dim": 32,
                  "num_train_timesteps": 20, "spatial_softmax_num_keypoints": 8},
}


def _head(policy):
    """The layer whose output rows are the 88 action dims."""
    if policy.name == "act":
        return policy.model.action_head                   # Linear(dim_model, 88)
    return policy.diffusion.unet.final_conv[-1]           # Conv1d(down_dims[0], 88, 1)


def _batch(ds, rows: np.ndarray) -> dict:
    return torch.utils.data.default_collate([ds[int(i)] for i in rows])


@pytest.fixture(scope="module", params=["act", "diffusion"])
def setup(request, export):
    torch.manual_seed(0)
    cfg = TrainConfig(policy=request.param, overrides=TINY[request.param])
    return (cfg, *make_policy_and_data(export, cfg))


def test_human_rows_give_the_robot_dims_no_gradient(setup, export):
    cfg, policy, pre, post, ds = setup
    cols = export_columns(export)
    start = cols["sample_start"].astype(bool)
    human = np.flatnonzero(start & (cols["source"] == HUMAN))[:6]
    robot = np.flatnonzero(start & (cols["source"] == ROBOT))[::97][:6]
    assert len(human) == len(robot) == 6
    head = _head(policy)
    policy.train()
    for step in range(2):  # a few CPU steps on human rows only
        raw = _batch(ds, human)
        assert (raw["source"] == HUMAN).all() and not raw["mask.action"][..., SHARED_DIM:].any()
        batch, mask = prepare(pre, raw, "cpu")
        policy.zero_grad()
        loss, info = policy_loss(policy, batch, mask)
        loss.backward()
        assert torch.isfinite(loss)
        assert torch.all(head.weight.grad[SHARED_DIM:] == 0), step
        assert torch.all(head.bias.grad[SHARED_DIM:] == 0), step
        assert head.weight.grad[:SHARED_DIM].abs().sum() > 0  # the shared dims do learn
        with torch.no_grad():
            for p in policy.parameters():
                if p.grad is not None:
                    p -= 1e-3 * p.grad
    # the policy's own (unmasked) loss would train the robot dims on the human placeholders
    policy.zero_grad()
    own, _ = policy.forward(pre(_batch(ds, human)))
    own.backward()
    assert head.weight.grad[SHARED_DIM:].abs().sum() > 0
    # robot rows do supervise the robot dims
    policy.zero_grad()
    loss, _ = policy_loss(policy, *prepare(pre, _batch(ds, robot), "cpu"))
    loss.backward()
    assert head.weight.grad[SHARED_DIM:].abs().sum() > 0
    # masked entries sit at the normalised mean (0), not at -mean/std of the robot's values
    batch, _ = prepare(pre, _batch(ds, human), "cpu")
    assert torch.all(batch["observation.state"][..., SHARED_DIM:] == 0)
    assert pre(_batch(ds, human))["observation.state"][..., SHARED_DIM:].abs().max() > 0.5


def test_sampler_draws_the_streams_one_to_one_over_lerobots_dataset(export):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=export, video_backend="pyav")
    src = np.asarray(ds.hf_dataset["source"]).reshape(-1)       # LeRobot's own row order
    start = np.asarray(ds.hf_dataset["sample_start"]).reshape(-1).astype(bool)
    # uniform draws over the sample starts would give the human stream its count's share
    assert (src[start] == HUMAN).mean() < 0.3
    draws = np.fromiter(iter(stream_sampler(export, num_samples=20_000, seed=1)), int)
    assert start[draws].all()
    assert abs((src[draws] == HUMAN).mean() - 0.5) < 0.015
    heavy = np.fromiter(iter(stream_sampler(export, 3.0, num_samples=20_000, seed=1)), int)
    assert abs((src[heavy] == HUMAN).mean() - 0.75) < 0.015
    # through LeRobot's DataLoader: the batches are the drawn rows
    loader = torch.utils.data.DataLoader(ds, batch_size=8,
                                         sampler=stream_sampler(export, num_samples=16, seed=2))
    got = torch.cat([b["index"] for b in loader]).numpy()
    want = np.fromiter(iter(stream_sampler(export, num_samples=16, seed=2)), int)
    assert np.array_equal(got, want)


@pytest.mark.parametrize("policy", ["act", "diffusion"])
def test_train_writes_a_loadable_lerobot_policy(export, tmp_path, policy):
    from lerobot.policies.factory import get_policy_class

    res = train(export, tmp_path / policy,
                TrainConfig(policy=policy, steps=3, batch_size=4, overrides=TINY[policy]))
    assert len(res.losses) == 3 and all(np.isfinite(res.losses))
    assert 0 < res.human_fraction < 1  # both streams drawn
    model = tmp_path / policy / "pretrained_model"
    assert {"config.json", "model.safetensors"} <= {p.name for p in model.iterdir()}
    record = json.loads((tmp_path / policy / "train.json").read_text())
    assert record["losses"] == res.losses and record["config"]["policy"] == policy
    loaded = get_policy_class(policy).from_pretrained(model)
    assert loaded.config.output_features["action"].shape == (88,)
    # same seed, same run
    again = train(export, tmp_path / f"{policy}2",
                  TrainConfig(policy=policy, steps=3, batch_size=4, overrides=TINY[policy]))
    assert again.losses == res.losses


def test_train_command(export, tmp_path):
    out = tmp_path / "act"
    args = [sys.executable, "-m", "simdex.integrations.lerobot_train", "--dataset", str(export),
            "--out", str(out), "--policy", "act", "--steps", "2", "--batch-size", "4", "--json"]
    for k, v in TINY["act"].items():
        args += ["--set", f"{k}={v}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    res = subprocess.run(args, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 2 and np.isfinite(summary["final_loss"])
    assert (out / "pretrained_model" / "model.safetensors").is_file()
    # an existing output is refused with one line, no traceback
    res = subprocess.run(args, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 2 and "exists" in res.stderr and "Traceback" not in res.stderr
    bad = [*args[:6], str(tmp_path / "bad"), *args[7:], "--set", "no_such_field=1"]
    res = subprocess.run(bad, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 2 and "no_such_field" in res.stderr and "Traceback" not in res.stderr


def test_lerobot_train_itself_reads_the_export(export, tmp_path):
    """``lerobot-train`` (uniform sampling, unmasked loss) runs on the export too."""
    out = tmp_path / "lerobot_train"
    args = [str(Path(sys.executable).parent / "lerobot-train"), f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={export}", "--dataset.video_backend=pyav", "--policy.type=act",
            "--policy.device=cpu", "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=30",
            "--policy.n_action_steps=30", "--steps=2", "--batch_size=2", "--num_workers=0",
            "--wandb.enable=false", "--save_checkpoint=true", "--save_freq=2",
            f"--output_dir={out}"]
    args += [f"--policy.{k}={v}" for k, v in TINY["act"].items()]
    res = subprocess.run(args, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert list(out.glob("checkpoints/*/pretrained_model/model.safetensors"))
