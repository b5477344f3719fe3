"""Fault family 5: what describes the data. Hand-edited manifests and run records, files a
store or run does not list, readers that must check what they read, an alignment fitted to
another pool, and empty results. Each is refused in one line naming the file, or named."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
from _faults import G1, cli, copy_episodes, flip, one_line_error

from simdex.cascade.mine import MineConfig, mine, sample_random
from simdex.cascade.run import Run
from simdex.errors import InputError, StoreError
from simdex.pool import Pool
from simdex.robot import RobotStore
from simdex.robot.align import AlignSettings, align
from simdex.store import SEAL, canonical_sha256

QUICK = ["--stages", "recall,rank", "--anchor-stride", "200"]


def _quick() -> MineConfig:
    return MineConfig(stages=("recall", "rank"), anchor_stride=200)


def _edit(path: Path, fn, keep_seal: bool = True) -> None:
    """Edit a JSON record by hand: ``fn(doc)`` changes it in place; the old seal is kept (a
    hand edit), or dropped with ``keep_seal`` False (a record of an earlier simdex)."""
    doc = json.loads(path.read_text())
    fn(doc)
    if not keep_seal:
        doc.pop(SEAL, None)
    path.write_text(json.dumps(doc, indent=1))


@pytest.fixture(scope="module")
def run_dir(real_pool, g1_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("trust_run") / "run"
    mine(g1_store, real_pool, out, _quick())
    return out


def _copy(src: Path, dst: Path) -> Path:
    return Path(shutil.copytree(src, dst))


# -- 1. manifests and run records check themselves ---------------------------------------------

MANIFEST_EDITS = {
    "n_samples": lambda m: m.update(n_samples=m["n_samples"] * 4),
    "n_frames": lambda m: m.update(n_frames=m["n_frames"] + 1),
    "settings": lambda m: m["settings"].update(shard_episodes=1),
    "source_root": lambda m: m.update(source_root="/elsewhere"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_EDITS))
def test_a_hand_edited_manifest_is_refused_by_every_reader(real_pool, g1_store, tmp_path, capsys,
                                                           case):
    pool = _copy(real_pool.path, tmp_path / "pool")
    _edit(pool / "manifest.json", MANIFEST_EDITS[case])
    for argv in (["verify", pool], ["pool", "info", pool],
                 ["mine", "--robot", g1_store.path, "--pool", pool, "--out", tmp_path / "run",
                  *QUICK]):
        code, _, err = cli(capsys, *argv)
        line = one_line_error(err)
        assert code == 2 and "manifest.json" in line and "self-checksum" in line, (argv, err)
    assert not (tmp_path / "run").exists()


def test_the_seal_is_of_the_content_not_the_bytes(real_pool, tmp_path):
    pool = _copy(real_pool.path, tmp_path / "pool")
    _edit(pool / "manifest.json", lambda m: None)  # re-indented, same content
    assert Pool.open(pool).sealed
    doc = json.loads((pool / "manifest.json").read_text())
    assert doc[SEAL] == canonical_sha256(doc)


def test_counts_are_checked_against_the_arrays_even_without_a_seal(real_pool, g1_store, tmp_path,
                                                                  capsys):
    """The issue's case: n_samples raised in a pool's manifest let the 5 % cap mine 237 samples
    instead of 66. With the seal dropped too, the count still disagrees with the arrays."""
    pool = _copy(real_pool.path, tmp_path / "pool")
    n = real_pool.n_samples
    _edit(pool / "manifest.json", lambda m: m.update(n_samples=n * 4), keep_seal=False)
    for argv in (["verify", pool],
                 ["mine", "--robot", g1_store.path, "--pool", pool, "--out", tmp_path / "run",
                  *QUICK]):
        code, _, err = cli(capsys, *argv)
        line = one_line_error(err)
        assert code == 2 and f"n_samples says {n * 4}" in line, line
        assert f"samples/episode.npy holds {n:,}" in line, line


def test_a_store_of_an_earlier_simdex_opens_and_is_named(real_pool, tmp_path, capsys, caplog):
    pool = _copy(real_pool.path, tmp_path / "pool")
    _edit(pool / "manifest.json", lambda m: None, keep_seal=False)
    with caplog.at_level(logging.WARNING):
        opened = Pool.open(pool)
    assert not opened.sealed and opened.n_samples == real_pool.n_samples
    assert "no self-checksum" in caplog.text
    code, out, err = cli(capsys, "verify", pool)
    assert code == 0 and "no self-checksum" in out, err
    code, _, err = cli(capsys, "verify", pool, "--strict")
    assert code == 2 and "no self-checksum" in one_line_error(err)


def test_an_alignment_edited_into_a_robot_manifest_is_refused(g1_store, tmp_path):
    robot = _copy(g1_store.path, tmp_path / "robot")
    _edit(robot / "manifest.json", lambda m: m.update(alignment={"hands": {}, "speed_ratio": 3.9,
                                                                  "pool": {}}))
    with pytest.raises(StoreError, match="manifest.json: its content does not match its self"):
        RobotStore.open(robot)


RUN_EDITS = {
    "counts": lambda r: r["counts"].update(mined=r["counts"]["mined"] + 5),
    "config": lambda r: r["config"].update(per_anchor=3),
    "inputs": lambda r: r["inputs"]["pool"].update(path="/elsewhere"),
}


def _readers(run: Path, robot: Path, tmp: Path) -> list[list]:
    """Every verb that reads a run."""
    return [["verify", run], ["report", run, "--out", tmp / "report"],
            ["export", "lerobot", "--robot", robot, "--human", run, "--out", tmp / "ds",
             "--no-video"],
            ["train", "--robot", robot, "--human", run, "--out", tmp / "model", "--steps", "1"]]


@pytest.mark.parametrize("case", sorted(RUN_EDITS))
def test_a_hand_edited_run_json_is_refused_by_every_reader(run_dir, g1_store, tmp_path, capsys,
                                                           case):
    run = _copy(run_dir, tmp_path / "run")
    _edit(run / "run.json", RUN_EDITS[case])
    for argv in _readers(run, g1_store.path, tmp_path):
        code, _, err = cli(capsys, *argv)
        line = one_line_error(err)
        assert code == 2 and "run.json" in line and "self-checksum" in line, (argv, err)
    assert not (tmp_path / "ds").exists() and not (tmp_path / "model").exists()


def test_run_counts_are_checked_against_the_tables_even_without_a_seal(run_dir, tmp_path):
    run = _copy(run_dir, tmp_path / "run")
    n = Run.open(run_dir).mined.num_rows
    _edit(run / "run.json", RUN_EDITS["counts"], keep_seal=False)
    with pytest.raises(StoreError, match=f"counts.mined says {n + 5}, mined.parquet holds {n}"):
        Run.open(run)


# -- 3. every reader verifies ------------------------------------------------------------------


def test_a_flipped_byte_in_mined_parquet_is_refused_by_every_reader(run_dir, g1_store, tmp_path,
                                                                    capsys):
    """The issue's case: verify and report refused it, train and export read a changed score."""
    run = _copy(run_dir, tmp_path / "run")
    flip(run / "mined.parquet", 40)
    for argv in _readers(run, g1_store.path, tmp_path):
        code, _, err = cli(capsys, *argv)
        line = one_line_error(err)
        assert code == 2 and "mined.parquet: checksum mismatch" in line, (argv, err)


def test_flywheel_checks_its_inputs(real_pool, g1_store, tmp_path, capsys):
    pool = _copy(real_pool.path, tmp_path / "pool")
    flip(pool / "frames/action.npy")
    code, _, err = cli(capsys, "flywheel", g1_store.path, "--pool", pool, "--out",
                       tmp_path / "fw", "--steps", "1")
    assert code == 2 and "action.npy: checksum mismatch" in one_line_error(err)
    assert not (tmp_path / "fw").exists()


# -- 2. a store is exactly its manifest --------------------------------------------------------


def test_files_the_manifest_does_not_list_are_never_read(real_pool, g1_store, tmp_path, capsys):
    """The issue's case: a robot store's robot.npy and mask.npy copied into a pool were loaded,
    and training on that pool changed its loss."""
    pool = _copy(real_pool.path, tmp_path / "pool")
    for name in ("robot.npy", "mask.npy"):
        shutil.copy(g1_store.path / "frames" / name, pool / "frames" / name)
    opened = Pool.open(pool)
    assert opened.robot is None and opened.mask is None
    assert opened.unknown_files() == ["frames/mask.npy", "frames/robot.npy"]
    code, out, err = cli(capsys, "verify", pool)
    assert code == 0 and "frames/mask.npy, frames/robot.npy" in out, err
    code, _, err = cli(capsys, "verify", pool, "--strict")
    line = one_line_error(err)
    assert code == 2 and "2 file(s) the manifest does not list" in line
    assert "frames/mask.npy, frames/robot.npy" in line


def test_a_table_run_json_does_not_list_is_never_read(real_pool, run_dir, tmp_path, capsys):
    run = tmp_path / "random"
    sample_random(real_pool, 10, 0, run)
    shutil.copy(run_dir / "candidates.parquet", run / "candidates.parquet")
    (run / "notes.txt").write_text("mine")
    assert Run.open(run).candidates is None
    code, out, err = cli(capsys, "verify", run)
    assert code == 0 and "candidates.parquet, notes.txt" in out, err
    code, _, err = cli(capsys, "verify", run, "--strict")
    assert code == 2 and "candidates.parquet, notes.txt" in one_line_error(err)


def test_mine_overwrite_leaves_nothing_unknown(real_pool, g1_store, tmp_path, capsys):
    out = _copy(real_pool.path, tmp_path / "out")  # a pool, and more, where the run goes
    (out / "thesis.tex").write_text("replaced on purpose")
    (out / ".hidden").write_text("x")
    code, _, err = cli(capsys, "mine", "--robot", g1_store.path, "--pool", real_pool.path,
                       "--out", out, "--overwrite", *QUICK)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["candidates.parquet", "mined.parquet",
                                                     "run.json"]
    code, _, err = cli(capsys, "verify", out, "--strict")
    assert code == 0, err


# -- 4. alignment provenance -------------------------------------------------------------------


@pytest.fixture(scope="module")
def aligned(g1_store, tmp_path_factory):
    """A robot store aligned to a small pool that then grows (``pool add``)."""
    tmp = tmp_path_factory.mktemp("trust_align")
    root = copy_episodes(tmp / "root", ["basic_pick_and_place/0.hdf5", "open_close/1.hdf5"])
    pool = Pool.build(root, tmp / "pool", workers=1)
    robot = _copy(g1_store.path, tmp / "robot")
    align(robot, pool, AlignSettings(pool_samples=2_000, robot_frames=300))
    before = RobotStore.open(robot).alignment.pool["sha256"]
    Pool.add(tmp / "pool", [copy_episodes(tmp / "more", ["open_close/3.hdf5"])], workers=1)
    return tmp, robot, before


def test_mining_a_pool_that_changed_since_the_fit_is_refused(aligned, capsys):
    tmp, robot, before = aligned
    pool = tmp / "pool"
    code, _, err = cli(capsys, "mine", "--robot", robot, "--pool", pool, "--out", tmp / "run",
                       *QUICK)
    line = one_line_error(err)
    assert code == 2, err
    assert f"the alignment was fitted on pool {pool.resolve()} (checksum {before[:12]})" in line
    assert "this pool changed since (grown or rebuilt" in line
    assert "re-run `simdex robot align" in line and "`--no-align`" in line
    assert not (tmp / "run").exists()


def test_mining_another_pool_names_both(aligned, real_pool, capsys):
    tmp, robot, _ = aligned
    code, _, err = cli(capsys, "mine", "--robot", robot, "--pool", real_pool.path, "--out",
                       tmp / "run2", *QUICK)
    line = one_line_error(err)
    assert code == 2 and f"this pool ({real_pool.path}, checksum" in line and "differs" in line


def test_a_stale_alignment_is_applied_only_when_allowed(aligned, capsys, caplog):
    tmp, robot, _ = aligned
    with caplog.at_level(logging.WARNING):
        code, _, err = cli(capsys, "mine", "--robot", robot, "--pool", tmp / "pool", "--out",
                           tmp / "stale", "--allow-stale-align", *QUICK)
    assert code == 0, err
    assert "changed since" in caplog.text and "applied anyway (--allow-stale-align)" in caplog.text
    assert Run.open(tmp / "stale").info["inputs"]["robot"]["aligned_to"] == str(
        (tmp / "pool").resolve())
    code, _, err = cli(capsys, "mine", "--robot", robot, "--pool", tmp / "pool", "--out",
                       tmp / "raw", "--no-align", *QUICK)
    assert code == 0, err
    assert Run.open(tmp / "raw").info["inputs"]["robot"]["aligned_to"] is None


def test_flywheel_refuses_a_stale_alignment_unless_allowed(aligned, capsys):
    tmp, robot, _ = aligned
    args = ("flywheel", robot, "--pool", tmp / "pool", "--rounds", "1", "--steps", "2",
            "--patience", "1", "--batch-size", "8")
    code, _, err = cli(capsys, *args, "--out", tmp / "fw")
    assert code == 2 and "changed since" in one_line_error(err)
    assert not (tmp / "fw" / "candidates" / "run.json").exists()
    code, _, err = cli(capsys, *args, "--out", tmp / "fw2", "--allow-stale-align")
    assert code == 0, err
    info = Run.open(tmp / "fw2" / "candidates").info
    assert info["inputs"]["robot"]["aligned_to"] == str((tmp / "pool").resolve())


def test_align_to_a_missing_pool_stops_before_the_import(tmp_path, capsys):
    code, _, err = cli(capsys, "robot", "import", G1, "--embodiment", "g1_inspire", "--out",
                       tmp_path / "robot", "--align-to", tmp_path / "nope", "--workers", "1")
    assert code == 2 and "nope: no such store directory" in one_line_error(err)
    assert not (tmp_path / "robot").exists()  # no import ran


# -- 5. empty results are errors ---------------------------------------------------------------


def test_a_pool_of_only_too_short_episodes_is_refused(tmp_path, capsys):
    short = copy_episodes(tmp_path / "root", ["lock_unlock_key/9.hdf5", "sort_beads/9.hdf5",
                                              "charge_uncharge_airpods/45.hdf5"])
    code, _, err = cli(capsys, "pool", "build", short, "--out", tmp_path / "pool",
                       "--workers", "1")
    line = one_line_error(err)
    assert code == 2 and "no sample: the 3 episode(s) read are all shorter than one 31-frame" \
        in line and "longest 29 frames" in line, line
    assert not (tmp_path / "pool").exists()
    with pytest.raises(InputError, match="the pool would be empty"):
        Pool.build(short, tmp_path / "pool", workers=1)
