"""``simdex.integrations.lerobot`` on a real export: the two streams drawn 1:1 and a masked loss
under which human rows give the 46 robot dims exactly zero gradient (a few CPU steps)."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from simdex.cascade.mine import MineConfig, mine
from simdex.export import ExportConfig, export_lerobot
from simdex.integrations.lerobot import export_columns, masked_loss, stream_sampler, stream_weights
from simdex.layout import SHARED_DIM


@pytest.fixture(scope="module")
def export(g1_store, real_pool, tmp_path_factory):
    root = tmp_path_factory.mktemp("integ")
    mine(g1_store, real_pool, root / "run",
         MineConfig(anchor_stride=100, stages=("recall", "rank")))
    out = root / "ds"
    export_lerobot(g1_store, root / "run", out,
                   config=ExportConfig(video=False, robot_episodes=tuple(range(6))))
    return out


def test_streams_are_drawn_one_to_one(export):
    cols = export_columns(export)
    src, start = cols["source"], cols["sample_start"].astype(bool)
    assert (src == 1).mean() < 0.5  # human frames are the minority of rows
    w = stream_weights(src, start)
    assert w[~start].sum() == 0 and w.sum() == pytest.approx(2.0)
    assert w[src == 0].sum() == pytest.approx(1.0) and w[src == 1].sum() == pytest.approx(1.0)
    draws = np.fromiter(iter(stream_sampler(export, num_samples=20_000, seed=3)), int)
    assert abs((src[draws] == 1).mean() - 0.5) < 0.02 and start[draws].all()
    again = np.fromiter(iter(stream_sampler(export, num_samples=20_000, seed=3)), int)
    assert np.array_equal(draws, again)  # seeded
    heavy = stream_weights(src, start, human_weight=3.0)
    assert heavy[src == 1].sum() / heavy.sum() == pytest.approx(0.75)


def test_masked_loss_gives_masked_dims_no_gradient(export):
    data = pq.read_table(export / "data/chunk-000/file-000.parquet").to_pydict()
    action = torch.tensor(np.asarray(data["action"], np.float32))
    mask = torch.tensor(np.asarray(data["mask.action"], bool))
    src = np.asarray(data["source"]).reshape(-1)
    human = torch.tensor(np.flatnonzero(src == 1))
    robot = torch.tensor(np.flatnonzero(src == 0))
    assert len(human) and not mask[human][:, SHARED_DIM:].any()
    torch.manual_seed(0)
    model = torch.nn.Linear(88, 88)
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    x = torch.randn(len(action), 88)
    for _ in range(3):  # a few CPU steps on human rows only
        opt.zero_grad()
        batch = {"action": action[human][:, None], "mask.action": mask[human][:, None],
                 "action_is_pad": torch.zeros(len(human), 1, dtype=torch.bool)}
        loss = masked_loss(model(x[human])[:, None], batch)
        loss.backward()
        assert torch.all(model.weight.grad[SHARED_DIM:] == 0)  # robot dims: no gradient
        assert torch.all(model.bias.grad[SHARED_DIM:] == 0)
        assert model.weight.grad[:SHARED_DIM].abs().sum() > 0
        opt.step()
    # robot rows do train the robot dims; padding counts nowhere
    opt.zero_grad()
    batch = {"action": action[robot][:, None], "mask.action": mask[robot][:, None],
             "action_is_pad": torch.ones(len(robot), 1, dtype=torch.bool)}
    assert masked_loss(model(x[robot])[:, None], batch).item() == 0.0
    batch["action_is_pad"][:] = False
    masked_loss(model(x[robot])[:, None], batch).backward()
    assert model.bias.grad[SHARED_DIM:].abs().sum() > 0


def test_set_values_are_parsed_as_literals_never_evaluated():
    import argparse

    import pytest

    from simdex.integrations.lerobot_train import _override

    assert _override("dim_model=64") == ("dim_model", 64)
    assert _override("lr=1e-4") == ("lr", 1e-4)
    assert _override("use_vae=True") == ("use_vae", True)
    assert _override("use_vae=false") == ("use_vae", False)
    assert _override("crop_shape=(84, 84)") == ("crop_shape", (84, 84))
    assert _override("dims=[1, 2]") == ("dims", [1, 2])
    assert _override("backbone=resnet18") == ("backbone", "resnet18")
    assert _override("x=__import__('os').getcwd()") == ("x", "__import__('os').getcwd()")
    with pytest.raises(argparse.ArgumentTypeError):
        _override("no_equals_sign")
