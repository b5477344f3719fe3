"""Robot import: bad inputs, determinism, resume, resampling, and the "poses" kinematics."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_lerobot import copy_v21

from simdex.cli import main
from simdex.errors import InputError
from simdex.layout import ROBOT, SHARED_DIM
from simdex.robot import Embodiment, ForwardKinematics, RobotStore
from simdex.robot.embodiment import BUILTIN_DIR
from simdex.robot.store import ImportTask, import_shard

G1_TOML = BUILTIN_DIR / "g1_inspire" / "embodiment.toml"


def _edit(path: Path, fn) -> None:
    pq.write_table(fn(pq.read_table(path)), path)


def _set_length(root: Path, episode: int, length: int) -> None:
    p = root / "meta" / "episodes.jsonl"
    rows = [json.loads(x) for x in p.read_text().splitlines()]
    for r in rows:
        if r["episode_index"] == episode:
            r["length"] = length
    p.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _set_fps(root: Path, fps: float) -> None:
    p = root / "meta" / "info.json"
    info = json.loads(p.read_text())
    info["fps"] = fps
    p.write_text(json.dumps(info))


def _store_bytes(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes()
            for p in sorted(path.rglob("*")) if p.is_file()}


def test_bad_episodes_are_reported_and_others_imported(tmp_path, capsys):
    root = copy_v21(tmp_path / "ds", [0, 1, 3, 5, 6, 9])
    d = "data/chunk-000/episode_{:06d}.parquet"

    def nan_frames(t: pa.Table) -> pa.Table:
        s = np.stack(t.column("observation.state").to_numpy(zero_copy_only=False))
        s[40:45, 5] = np.nan
        col = pa.FixedSizeListArray.from_arrays(pa.array(s.ravel(), pa.float32()), 26)
        return t.set_column(t.column_names.index("observation.state"), "observation.state", col)

    _edit(root / d.format(3), nan_frames)
    _edit(root / d.format(5), lambda t: t.rename_columns(
        ["observation.states" if c == "observation.state" else c for c in t.column_names]))
    _edit(root / d.format(6), lambda t: t.slice(0, 20))
    _set_length(root, 6, 20)
    (root / d.format(9)).unlink()
    out = tmp_path / "robot"
    assert main(["robot", "import", str(root), "--embodiment", "g1_inspire", "--out", str(out),
                 "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["robot", "info", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 2 and s["embodiment"] == "g1_inspire" and s["robot_dims"] == 26
    errs = {e["path"].rsplit("episode ", 1)[1]: e["reason"] for e in s["errors"]}
    assert all(e["path"].startswith(str(root.resolve())) for e in s["errors"])
    assert set(errs) == {"3", "5", "6", "9"}
    assert "field 'observation.state': non-finite" in errs["3"] and "first 40" in errs["3"]
    assert "field 'observation.state': no such column" in errs["5"]
    assert "field length: 20 frames" in errs["6"]
    assert "episode_000009.parquet is missing" in errs["9"]
    store = RobotStore.open(out)
    assert store.column("path").tolist() == ["episode_000000", "episode_000001"]
    assert store.manifest["source_root"] == str(root.resolve())


def test_byte_identical_for_any_workers_and_resumable(tmp_path):
    root = copy_v21(tmp_path / "ds", [0, 1, 2])
    a = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "a", workers=1,
                                  shard_episodes=1)
    RobotStore.import_dataset(root, "g1_inspire", tmp_path / "b", workers=2, shard_episodes=1)
    assert _store_bytes(tmp_path / "a") == _store_bytes(tmp_path / "b")
    # A killed run: shard 0 complete, shard 1 half-written, no manifest. Resume gives the same.
    c = tmp_path / "c"
    shards = tmp_path / ".c.partial" / "_shards"  # shards are built beside the output
    import_shard(ImportTask(str(root.resolve()), str(G1_TOML), (0,), str(shards / "000000")))
    (shards / "000001").mkdir(parents=True)
    (shards / "000001/action.npy").write_bytes(b"partial")
    with pytest.raises(Exception, match="no such store"):
        RobotStore.open(c)
    RobotStore.import_dataset(root, "g1_inspire", c, workers=1, shard_episodes=1)
    assert _store_bytes(c) == _store_bytes(tmp_path / "a")
    assert a.n_frames == 479 + 393 + 343 and a.n_samples == a.n_frames - 3 * 30


def test_embodiment_errors_name_file_and_field(tmp_path):
    folder = tmp_path / "emb"
    shutil.copytree(BUILTIN_DIR / "g1_inspire", folder)
    toml = (folder / "embodiment.toml").read_text()

    def load(text: str, name: str = "embodiment.toml"):
        (folder / name).write_text(text)
        emb = Embodiment.load(folder / name)
        return ForwardKinematics(emb)

    with pytest.raises(InputError, match="joint 'left_elbow_jnt' is not in the model"):
        load(toml.replace('"left_elbow_joint"', '"left_elbow_jnt"'), "a.toml")
    with pytest.raises(InputError, match="body 'R_ring_tipp' is not in the model"):
        load(toml.replace('"R_ring_tip"', '"R_ring_tipp"'), "b.toml")
    with pytest.raises(InputError, match="link 'right_wrist_link' is not in"):
        load(toml.replace('"right_wrist_yaw_link"', '"right_wrist_link"'), "c.toml")
    (folder / "broken.urdf").write_text(
        (folder / "inspire_hand_left.urdf").read_text().replace(
            '<parent link="L_hand_base_link"', '<parent link="L_nowhere"', 1))
    with pytest.raises(InputError, match="model does not (load|compile)"):
        load(toml.replace('"inspire_hand_left.urdf"', '"broken.urdf"'), "d.toml")
    with pytest.raises(InputError, match="at most 46"):
        load(toml.replace("indices = [0,", "indices = [" + "0, " * 30 + "0,"), "e.toml")
    with pytest.raises(InputError, match=r"hands.left.knuckles: needs"):
        load(toml.replace('middle = { body = "L_middle_proximal" }, ', ""), "f.toml")
    with pytest.raises(InputError, match="not a built-in embodiment"):
        Embodiment.load("no_such_robot")


def test_resampling_to_30hz(tmp_path):
    ref = RobotStore.import_dataset(copy_v21(tmp_path / "ref", [0]), "g1_inspire",
                                    tmp_path / "r30", workers=1)
    src = np.asarray(ref.robot[:, :26], dtype=np.float64)
    for fps, n, check in ((60.0, 240, lambda r: np.allclose(r, src[::2][:240], atol=1e-6)),
                          (45.0, 319, lambda r: np.allclose(r[1], (src[1] + src[2]) / 2,
                                                            atol=1e-6))):
        root = copy_v21(tmp_path / f"ds{int(fps)}", [0])
        _set_fps(root, fps)
        s = RobotStore.import_dataset(root, "g1_inspire", tmp_path / f"r{int(fps)}", workers=1)
        assert s.n_frames == n and check(np.asarray(s.robot[:, :26]))
    bad = copy_v21(tmp_path / "ds0", [0])
    _set_fps(bad, 0.5)
    with pytest.raises(InputError, match=r"no episode could be imported \(1 skipped\); first: "
                                         r".*episode 0: field fps: 0.5 cannot be resampled"):
        RobotStore.import_dataset(bad, "g1_inspire", tmp_path / "r0", workers=1)


def test_poses_kinematics_matches_mujoco(tmp_path):
    """The same motion given as wrist poses and fingertips gives the same shared action."""
    import mujoco
    from scipy.spatial.transform import Rotation

    from simdex.sources.lerobot import LeRobotDataset, feature_array

    root = copy_v21(tmp_path / "ds", [1])
    mj = RobotStore.import_dataset(root, "g1_inspire", tmp_path / "mj", workers=1)
    emb = Embodiment.load("g1_inspire")
    fk = ForwardKinematics(emb)
    table = LeRobotDataset.open(root).episode_table(1)
    adr, q = fk.joint_values({"observation.state": feature_array(table, "observation.state")})
    wrist, tips = fk.run(adr, q)
    quat = Rotation.from_matrix(wrist[:, :, :3, :3].reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]]
    cols = np.concatenate([wrist[:, :, :3, 3], quat.reshape(-1, 2, 4), tips.reshape(-1, 2, 15)],
                          axis=2).reshape(len(q), 44)
    p = root / "data/chunk-000/episode_000001.parquet"
    _edit(p, lambda t: t.append_column("poses", pa.FixedSizeListArray.from_arrays(
        pa.array(cols.ravel(), pa.float64()), 44)))
    # Knuckles as constants in the native wrist frame, read off the model at rest.
    d = mujoco.MjData(fk.model)
    mujoco.mj_kinematics(fk.model, d)
    lines = ['name = "g1_poses"', 'kinematics = "poses"', "",
             '[robot_dims]', 'feature = "observation.state"', f"indices = {list(range(26))}"]
    for h, (side, S) in enumerate((("left", "L"), ("right", "R"))):
        b = d.body(f"{S}_hand_base_link")
        R, o = b.xmat.reshape(3, 3), b.xpos

        def kn(name: str, R=R, o=o, S=S) -> list[float]:
            return [float(x) for x in R.T @ (d.body(f"{S}_{name}_proximal").xpos - o)]

        base = h * 22
        tips_t = ", ".join(f'{f} = {{ feature = "poses", index = {base + 7 + 3 * k} }}' for k, f in
                           enumerate(("thumb", "index", "middle", "ring", "little")))
        lines += [f"[hands.{side}]",
                  f'wrist = {{ position = {{ feature = "poses", index = {base} }}, rotation = '
                  f'{{ feature = "poses", index = {base + 3}, format = "quat_wxyz" }} }}',
                  f"tips = {{ {tips_t} }}",
                  f'knuckles = {{ middle = {kn("middle")}, index = {kn("index")}, '
                  f'little = {kn("pinky")} }}']
    (tmp_path / "poses.toml").write_text("\n".join(lines) + "\n")
    ps = RobotStore.import_dataset(root, tmp_path / "poses.toml", tmp_path / "ps", workers=1)
    assert ps.n_frames == mj.n_frames == 393
    assert np.allclose(np.asarray(ps.action, np.float32), np.asarray(mj.action, np.float32),
                       atol=2e-3)
    assert np.array_equal(ps.mask, mj.mask)
    assert ps.mask[:, :SHARED_DIM][:-1].all() and ps.mask[:, ROBOT].sum(axis=1).max() == 26


def test_resampling_is_reported(tmp_path, capsys):
    """A 60 fps dataset says it was resampled, in the log of the import and in robot info; a
    30 Hz one says it was not. Dims without a name in info.json take the embodiment's joint."""
    root = copy_v21(tmp_path / "ds60", [0])
    _set_fps(root, 60.0)
    assert main(["robot", "import", str(root), "--embodiment", "g1_inspire",
                 "--out", str(tmp_path / "r60")]) == 0
    assert "60 fps resampled to 30 Hz" in capsys.readouterr().out
    s = RobotStore.open(tmp_path / "r60").summary()
    assert s["fps_source"] == 60.0 and s["resampled"].startswith("60 fps resampled to 30 Hz")
    assert main(["robot", "info", str(tmp_path / "r60")]) == 0
    assert "60 fps resampled to 30 Hz" in capsys.readouterr().out
    root30 = copy_v21(tmp_path / "ds30", [0])
    p = root30 / "meta" / "info.json"
    info = json.loads(p.read_text())
    for f in ("action", "observation.state"):
        info["features"][f]["names"] = None
    p.write_text(json.dumps(info))
    r30 = RobotStore.import_dataset(root30, "g1_inspire", tmp_path / "r30", workers=1)
    assert r30.summary()["resampled"] == ""
    names = r30.manifest["settings"]["robot_names"]
    assert names["state"][0] == "left_shoulder_pitch_joint"
    assert names["state"][14] == "L_pinky_proximal_joint"
    assert main(["robot", "info", str(tmp_path / "r30")]) == 0
    assert "30 fps (no resampling)" in capsys.readouterr().out
