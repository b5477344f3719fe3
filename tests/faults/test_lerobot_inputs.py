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
    "fps_missing": (lambda r: _info(r, lambda i: json.dumps(
        {k: v for k, v in i.items() if k != "fps"})), "'fps' is missing"),
    "chunks_size_zero": (lambda r: _info(r, lambda i: json.dumps({**i, "chunks_size": 0})),
                         "chunks_size = 0: expected a positive integer"),
    "chunks_size_negative": (lambda r: _info(r, lambda i: json.dumps({**i, "chunks_size": -5})),
                             "chunks_size = -5"),
    "episode_listed_twice_differently": (
        lambda r: _append_line(r, 1, lambda e: {**e, "length": 10}),
        "episode_index 1 is listed twice, differently (lines 2 and 4)"),
    "every_state_wider_than_declared": (
        lambda r: [_edit_episode(r, i, _widen) for i in EPISODES], "declares shape [26]"),
    "every_frame_beyond_the_limits": (
        lambda r: [_edit_episode(r, i, _state(1000.0, slice(None))) for i in EPISODES],
        "every frame is beyond the joint limits: field 'observation.state'[3] "
        "(left_elbow_joint)"),
}


def _append_line(root: Path, i: int, fn=lambda e: e) -> None:
    """Append episode ``i``'s line of ``meta/episodes.jsonl`` again (changed by ``fn``)."""
    p = root / "meta/episodes.jsonl"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines + [json.dumps(fn(json.loads(lines[i])))]) + "\n")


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


def _state(value, rows=slice(5, 7), cols=3, name="observation.state"):
    def fn(t: pa.Table) -> pa.Table:
        col = np.array(t.column(name).to_pylist(), np.float32)
        col[rows, cols] = value
        return _set_column(t, name, col)
    return fn


def _set_column(t: pa.Table, name: str, col: np.ndarray) -> pa.Table:
    return t.set_column(t.column_names.index(name), name,
                        pa.array(list(col), pa.list_(pa.float32(), col.shape[1])))


def _widen(t: pa.Table) -> pa.Table:
    """A 40-D state where info.json declares 26."""
    col = np.array(t.column("observation.state").to_pylist(), np.float32)
    return _set_column(t, "observation.state", np.concatenate([col, col[:, :14]], axis=1))


EPISODE = {
    "data_missing": (lambda r: (r / "data/chunk-000/episode_000001.parquet").unlink(),
                     "is missing"),
    "data_corrupt": (lambda r: (r / "data/chunk-000/episode_000001.parquet").write_bytes(
        b"PAR1garbage"), "unreadable"),
    "state_nan": (lambda r: _edit_episode(r, 1, _state(np.nan)), "non-finite values"),
    "state_absurd": (lambda r: _edit_episode(r, 1, _state(1e9)), "= 1e+09 in frame 5"),
    "state_wider_than_declared": (lambda r: _edit_episode(r, 1, _widen),
                                  "data file data/chunk-000/episode_000001.parquet: field "
                                  "'observation.state' has 40 values per frame, meta/info.json "
                                  "declares shape [26]"),
    "hand_values_of_50": (lambda r: _edit_episode(r, 1, _state(50.0, slice(None), slice(14, 20))),
                          "every frame is beyond the joint limits: field "
                          "'observation.state'[14] (L_pinky_proximal_joint): 393 of 393 frames"),
    "commanded_hand_values_of_50": (
        lambda r: _edit_episode(r, 1, _state(50.0, slice(None), 20, "action")),
        "field 'action'[20] (R_pinky_proximal_joint)"),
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
    # knuckles that coincide (a gripper's two jaws at rest) leave no wrist frame: refused at
    # load, never imported with every frame marked invalid
    "knuckles_coincide": (lambda f, t: t.write_text(t.read_text().replace(
        'index = { body = "L_index_proximal" }', 'index = { body = "L_middle_proximal" }', 1)),
        "hands.left: knuckles middle and index coincide"),
}


@pytest.mark.parametrize("case", sorted(EMBODIMENT))
def test_bad_embodiment_is_one_line_exit_2(dataset, tmp_path, capsys, case):
    damage, fragment = EMBODIMENT[case]
    toml = _embodiment(tmp_path, damage)
    code, _, err = cli(capsys, "robot", "import", dataset, "--embodiment", toml,
                       "--out", tmp_path / "robot", "--workers", "1")
    assert code == 2
    assert fragment in one_line_error(err)
    assert not (tmp_path / "robot").exists()  # nothing imported, nothing to clean up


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


def _import_with(dataset: Path, tmp_path: Path, damage) -> tuple[RobotStore, dict[str, str]]:
    root = shutil.copytree(dataset, tmp_path / "ds")
    damage(root)
    store = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "robot", workers=1)
    notes = dict(zip(store.errors.column("path").to_pylist(),
                     store.errors.column("reason").to_pylist(), strict=True))
    return store, notes


def test_an_episode_listed_twice_is_imported_once_and_counted(dataset, tmp_path):
    store, notes = _import_with(dataset, tmp_path, lambda r: _append_line(r, 1))
    assert store.column("path").tolist() == [f"episode_{i:06d}" for i in EPISODES]
    assert notes == {str(tmp_path / "ds/meta/episodes.jsonl"):
                     "episode_index 1 is listed 2 times (lines 2, 4); imported once"}


def test_timestamps_against_fps_are_noted_and_the_episode_kept(dataset, tmp_path):
    def at_60_hz(t: pa.Table) -> pa.Table:
        return t.set_column(t.column_names.index("timestamp"), "timestamp",
                            pa.array(np.arange(t.num_rows, dtype=np.float32) / 60))

    store, notes = _import_with(dataset, tmp_path,
                                lambda r: _edit_episode(r, 1, at_60_hz))
    assert store.n_episodes == 3
    (where, why), = notes.items()
    assert where == f"{tmp_path / 'ds'}: episode 1", where
    assert why.startswith("timestamps contradict fps 30 (meta/info.json): 392 of 392 steps "
                          "differ from 1/fps = 0.03333 s by more than 25% (median step "
                          "0.01667 s, 60 Hz); resampled by fps"), why


def test_frames_beyond_the_joint_limits_are_invalid_and_counted(dataset, tmp_path):
    """An elbow at 1000 rad in frames 5-6 of episode 1: those frames (no others) become invalid,
    their robot dims zeroed, and the note names the joint, the column and the range."""
    clean = RobotStore.import_dataset(dataset, "g1_inspire", tmp_path / "clean", workers=1)
    store, notes = _import_with(dataset, tmp_path, lambda r: _edit_episode(r, 1, _state(1000.0)))
    assert store.n_frames == clean.n_frames
    (why,) = notes.values()
    assert why.startswith("2 of 393 frames beyond the joint limits made invalid: field "
                          "'observation.state'[3] (left_elbow_joint): 2 of 393 frames beyond "
                          "its joint limits [-1.05, 2.09] by more than 1.57 (first frame 5; "
                          "values 0.8564 to 1000"), why
    f0 = int(clean.column("n_frames")[0])
    bad = np.zeros(clean.n_frames, bool)
    bad[f0 + 5:f0 + 7] = True
    valid, valid0 = np.asarray(store.valid), np.asarray(clean.valid)
    assert (valid[bad] == 0).all() and (valid0[bad] != 0).all()
    assert (valid[~bad] == valid0[~bad]).all()
    state = np.asarray(store.robot_state)
    assert np.abs(state).max() < 10 and (state[bad] == 0).all()
    # the windows over frames 5-6 are no longer valid samples
    n_valid = lambda st: int((np.asarray(st.sample_valid) > 0).sum())  # noqa: E731
    assert n_valid(store) == n_valid(clean) - 7


def test_joint_limit_violations_of_the_real_g1_data(dataset):
    """The bundled recordings sit inside every limit; wrong units are found column by column."""
    from simdex.robot.embodiment import Embodiment
    from simdex.robot.limits import joint_checks, joint_limit_violations
    from simdex.sources.lerobot import LeRobotDataset, feature_array

    emb = Embodiment.load("g1_inspire")
    assert len(joint_checks(emb)) == 52  # 26 measured (hand joint maps) + 26 commanded
    table = LeRobotDataset.open(dataset).episode_table(0)
    cols = {f: feature_array(table, f) for f in ("observation.state", "action")}
    found, beyond = joint_limit_violations(emb, cols)
    assert found == [] and beyond.shape == (479,) and not beyond.any()
    degrees = {f: np.degrees(c) for f, c in cols.items()}  # arms in degrees, hands scaled too
    found, beyond = joint_limit_violations(emb, degrees)
    assert beyond.all()
    assert {(v.feature, v.index) for v in found} >= {("observation.state", 3), ("action", 10)}


def test_v30_episode_rows_repeated(tmp_path):
    """v3.0 keeps its episodes in parquet: an exact repeated row is read once and noted, a
    repeat that differs names the rows."""
    from test_lerobot import write_v30

    from simdex.errors import InputError
    from simdex.sources.lerobot import LeRobotDataset

    root = write_v30(tmp_path / "v3", EPISODES)
    meta = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(meta).to_pylist()
    pq.write_table(pa.Table.from_pylist(rows + [rows[1]]), meta)
    ds = LeRobotDataset.open(root)
    assert [e.index for e in ds.episodes] == EPISODES
    assert ds.notes == [(str(root / "meta/episodes"),
                         "episode_index 1 is listed 2 times (rows 2, 4); imported once")]
    pq.write_table(pa.Table.from_pylist(rows + [{**rows[1], "length": 5}]), meta)
    with pytest.raises(InputError, match=r"meta/episodes: episode_index 1 is listed twice, "
                                         r"differently \(rows 2 and 4\)"):
        LeRobotDataset.open(root)
