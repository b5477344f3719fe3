"""Fault family 2: bad LeRobot datasets and embodiments. Metadata of any shape stops the import
with one line naming the file (exit 2); a bad episode is skipped with its reason, the others
imported; a changed setting or a fixed input is never hidden by stale shards."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _faults import cli, copy_v21, one_line_error, store_bytes

from simdex.robot import RobotStore
from simdex.robot.embodiment import BUILTIN_DIR

EPISODES = [0, 1, 2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return copy_v21(tmp_path_factory.mktemp("lr") / "ds", EPISODES)


def _info(root: Path, fn) -> None:
    p = root / "meta" / "info.json"
    p.write_text(fn(json.loads(p.read_text())))


METADATA = {
    "info_missing": (lambda r: (r / "meta/info.json").unlink(), "meta/info.json is missing"),
    "info_not_json": (lambda r: (r / "meta/info.json").write_text("{oops"), "unreadable"),
    "info_a_list": (lambda r: (r / "meta/info.json").write_text("[1, 2]"),
                    "expected a JSON object, found a list"),
    "info_not_utf8": (lambda r: (r / "meta/info.json").write_bytes(b"\xff\xfe{}"), "unreadable"),
    "fps_zero": (lambda r: _info(r, lambda i: json.dumps({**i, "fps": 0})), "fps = 0"),
    "fps_negative": (lambda r: _info(r, lambda i: json.dumps({**i, "fps": -30})), "fps = -30"),
    "fps_text": (lambda r: _info(r, lambda i: json.dumps({**i, "fps": "abc"})), "fps = 'abc'"),
    "fps_nan": (lambda r: _info(r, lambda i: json.dumps({**i, "fps": float("nan")})),
                "fps = nan"),
    "fps_absurd": (lambda r: _info(r, lambda i: json.dumps({**i, "fps": 1e9})), "fps = 1"),
    "features_a_list": (lambda r: _info(r, lambda i: json.dumps({**i, "features": [1]})),
                        "'features' is not a JSON object"),
    "version_unknown": (lambda r: _info(r, lambda i: json.dumps(
        {**i, "codebase_version": "v9"})), "codebase_version 'v9' is not supported"),
    "episodes_bad_line": (lambda r: (r / "meta/episodes.jsonl").write_text("{not json\n"),
                          "meta"),
    "episodes_wrong_type": (lambda r: (r / "meta/episodes.jsonl").write_text('[1, 2]\n'),
                            "meta"),
}


@pytest.mark.parametrize("case", sorted(METADATA))
def test_bad_metadata_is_one_line_exit_2(dataset, tmp_path, capsys, case):
    root = shutil.copytree(dataset, tmp_path / "ds")
    damage, fragment = METADATA[case]
    damage(root)
    code, _, err = cli(capsys, "robot", "import", root, "--embodiment", "g1_inspire",
                       "--out", tmp_path / "robot", "--workers", "1")
    assert code == 2
    line = one_line_error(err)
    assert fragment in line and str(root) in line, line
    assert not (tmp_path / "robot").exists()


def _edit_episode(root: Path, i: int, fn) -> None:
    p = root / f"data/chunk-000/episode_{i:06d}.parquet"
    pq.write_table(fn(pq.read_table(p)), p)


def _state(value, rows=slice(5, 7)):
    def fn(t: pa.Table) -> pa.Table:
        col = np.array(t.column("observation.state").to_pylist(), np.float32)
        col[rows, 3] = value
        j = t.column_names.index("observation.state")
        return t.set_column(j, "observation.state",
                            pa.array(list(col), pa.list_(pa.float32(), col.shape[1])))
    return fn


EPISODE = {
    "data_missing": (lambda r: (r / "data/chunk-000/episode_000001.parquet").unlink(),
                     "is missing"),
    "data_corrupt": (lambda r: (r / "data/chunk-000/episode_000001.parquet").write_bytes(
        b"PAR1garbage"), "unreadable"),
    "state_nan": (lambda r: _edit_episode(r, 1, _state(np.nan)), "non-finite values"),
    "state_absurd": (lambda r: _edit_episode(r, 1, _state(1e9)), "= 1e+09 in frame 5"),
}


@pytest.mark.parametrize("case", sorted(EPISODE))
def test_bad_episode_is_skipped_and_others_imported(dataset, tmp_path, case):
    root = shutil.copytree(dataset, tmp_path / "ds")
    damage, fragment = EPISODE[case]
    damage(root)
    store = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "robot", workers=1)
    assert store.column("path").tolist() == ["episode_000000", "episode_000002"]
    reasons = store.errors.column("reason").to_pylist()
    assert len(reasons) == 1 and fragment in reasons[0], reasons


def _embodiment(tmp_path: Path, fn) -> Path:
    folder = shutil.copytree(BUILTIN_DIR / "g1_inspire", tmp_path / "emb")
    toml = folder / "embodiment.toml"
    fn(folder, toml)
    return toml


EMBODIMENT = {
    "toml_malformed": (lambda f, t: t.write_text("name = [unclosed"), "embodiment.toml"),
    "model_missing": (lambda f, t: (f / "g1_body29_hand14.urdf").unlink(), "g1_body29_hand14"),
    "joint_unknown": (lambda f, t: t.write_text(t.read_text().replace(
        '"left_shoulder_pitch_joint"', '"no_such_joint"', 1)), "no_such_joint"),
}


@pytest.mark.parametrize("case", sorted(EMBODIMENT))
def test_bad_embodiment_is_one_line_exit_2(dataset, tmp_path, capsys, case):
    damage, fragment = EMBODIMENT[case]
    toml = _embodiment(tmp_path, damage)
    code, _, err = cli(capsys, "robot", "import", dataset, "--embodiment", toml,
                       "--out", tmp_path / "robot", "--workers", "1")
    assert code == 2
    assert fragment in one_line_error(err)


def test_unknown_embodiment_name(dataset, tmp_path, capsys):
    code, _, err = cli(capsys, "robot", "import", dataset, "--embodiment", "no_such_robot",
                       "--out", tmp_path / "robot")
    assert code == 2 and "no_such_robot" in one_line_error(err)


def _interrupt_assembly(monkeypatch):
    """Kill the build after every shard is done, just before assembly (the injected fault)."""
    import simdex.build

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(simdex.build, "assemble", boom)


def test_fps_changed_between_kill_and_rerun_gives_one_resampling(dataset, tmp_path,
                                                                  monkeypatch):
    root = shutil.copytree(dataset, tmp_path / "ds")
    with monkeypatch.context() as m:
        _interrupt_assembly(m)
        with pytest.raises(KeyboardInterrupt):
            RobotStore.import_dataset(root, "g1_inspire", tmp_path / "robot", workers=1,
                                      shard_episodes=1)
    assert len(list((tmp_path / ".robot.partial/_shards").glob("*/_DONE"))) == 3
    _info(root, lambda i: json.dumps({**i, "fps": 15}))
    resumed = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "robot", workers=1,
                                        shard_episodes=1)
    fresh = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "fresh", workers=1,
                                      shard_episodes=1)
    assert resumed.manifest["settings"]["fps_source"] == 15
    assert store_bytes(resumed.path) == store_bytes(fresh.path)


def test_a_fixed_input_is_imported_not_its_old_error(dataset, tmp_path):
    root = shutil.copytree(dataset, tmp_path / "ds")
    good = (root / "data/chunk-000/episode_000001.parquet").read_bytes()
    (root / "data/chunk-000/episode_000001.parquet").write_bytes(b"PAR1garbage")
    bad = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "robot", workers=1)
    assert bad.n_episodes == 2
    (root / "data/chunk-000/episode_000001.parquet").write_bytes(good)
    fixed = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "robot", workers=1)
    assert fixed.n_episodes == 3 and fixed.errors.num_rows == 0
