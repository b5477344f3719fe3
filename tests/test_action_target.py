"""The 88-D target's robot dims are the dataset's commanded ``action``; the policy's input reads
the joints as measured (``observation.state``), so no target row is copied into the input."""

from __future__ import annotations

import logging

import numpy as np
import pyarrow.parquet as pq
from conftest import G1

from simdex.layout import SHARED_DIM
from simdex.robot.embodiment import BUILTIN_DIR, Embodiment
from simdex.sources.lerobot import LeRobotDataset, feature_array
from simdex.train.data import ChunkSource

N = 26  # G1 arm and hand joints


def test_robot_dims_are_the_commanded_action(g1_store):
    emb = Embodiment.load("g1_inspire")
    assert (emb.robot_feature, emb.state_feature) == ("action", "observation.state")
    ds = LeRobotDataset.open(G1)
    t = ds.episode_table(0)
    first = int(g1_store.column("first_frame")[0])
    n = int(g1_store.column("n_frames")[0])
    np.testing.assert_allclose(g1_store.robot[first:first + n, :N], feature_array(t, "action"),
                               atol=1e-5)  # 30 Hz in, 30 Hz out: the values themselves
    np.testing.assert_allclose(g1_store.robot_state[first:first + n, :N],
                               feature_array(t, "observation.state"), atol=1e-5)
    assert not np.allclose(g1_store.robot[first:first + n, :N],
                           g1_store.robot_state[first:first + n, :N])


def test_no_target_row_is_copied_into_the_input(g1_store):
    src = ChunkSource(g1_store)
    b = src.gather(np.arange(0, len(src), 97))
    target0 = b.actions[:, 0, SHARED_DIM:SHARED_DIM + N]
    state = b.state[:, SHARED_DIM:SHARED_DIM + N]
    rows = g1_store.sample_start[src.samples[np.arange(0, len(src), 97)]]
    np.testing.assert_allclose(state, g1_store.robot_state[rows, :N], atol=1e-6)
    differs = ~np.isclose(state, target0, atol=1e-6).all(axis=1)
    assert differs.mean() > 0.9  # the commanded joints lead the measured ones
    for k in range(30):  # nor any later row of the chunk
        assert not np.array_equal(state, b.actions[:, k, SHARED_DIM:SHARED_DIM + N])


def test_export_keeps_action_and_state_apart(g1_store, tmp_path):
    from simdex.export import ExportConfig, export_lerobot

    export_lerobot(g1_store, None, tmp_path / "ds", config=ExportConfig(
        video=False, robot_episodes=(0, 1)))
    data = pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet").to_pydict()
    a = np.asarray(data["action"], np.float32)[:, SHARED_DIM:SHARED_DIM + N]
    s = np.asarray(data["observation.state"], np.float32)[:, SHARED_DIM:SHARED_DIM + N]
    n0 = int(g1_store.column("n_frames")[0])
    np.testing.assert_allclose(a[:n0], g1_store.robot[:n0, :N], atol=1e-6)
    np.testing.assert_allclose(s[:n0], g1_store.robot_state[:n0, :N], atol=1e-6)


def test_the_first_schema_still_loads_and_says_what_it_means(tmp_path, caplog):
    src = BUILTIN_DIR / "g1_inspire"
    import shutil

    dst = tmp_path / "emb"
    shutil.copytree(src, dst)
    toml = dst / "embodiment.toml"
    text = toml.read_text()
    head = text[:text.index("[robot_dims]")]
    toml.write_text(head + '[robot_dims]\nfeature = "observation.state"\nindices = [0, 1, 2]\n')
    with caplog.at_level(logging.WARNING):
        emb = Embodiment.load(toml)
    assert emb.robot_feature == emb.state_feature == "observation.state"
    assert "robot_dims.action" in caplog.text
