"""Fault family 3: faults during work. Kills, inputs changed between a kill and the rerun, reruns
over finished work, wrong output directories, concurrent writers, tampered stores and runs, a
full disk, and workers of a killed build. Nothing finished is lost; nothing stale is used."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from _faults import EGODEX, cli, copy_episodes, flip, one_line_error, store_bytes

from simdex.cascade.mine import MineConfig, mine
from simdex.cascade.run import Run
from simdex.errors import SimdexError, StoreError
from simdex.outdir import Lock
from simdex.pool import Pool

EPS = ["basic_pick_and_place/1", "open_close/3", "lock_unlock_key/9", "sort_beads/9"]


def _root(dst: Path, eps=EPS) -> Path:
    return copy_episodes(dst, [e + ".hdf5" for e in eps])


def _interrupt_assembly(monkeypatch):
    """The injected fault: a kill after every shard is done, just before assembly."""
    import simdex.build

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(simdex.build, "assemble", boom)


def _killed_build(root: Path, out: Path, monkeypatch) -> None:
    with monkeypatch.context() as m:
        _interrupt_assembly(m)
        with pytest.raises(KeyboardInterrupt):
            Pool.build(root, out, workers=1, shard_episodes=1)
    assert len(list(out.parent.glob(f".{out.name}.partial/_shards/*/_DONE"))) >= 3


CHANGES = {
    "added": lambda r: copy_episodes(r, ["add_remove_lid/0.hdf5"]),
    "removed": lambda r: (r / "open_close/3.hdf5").unlink(),
    "changed": lambda r: shutil.copy(EGODEX / "open_close/1.hdf5", r / "open_close/3.hdf5"),
    "renamed": lambda r: (r / "sort_beads/9.hdf5").rename(r / "sort_beads/8.hdf5"),
}


@pytest.mark.parametrize("change", sorted(CHANGES))
def test_inputs_changed_between_kill_and_rerun(tmp_path, monkeypatch, caplog, change):
    root = _root(tmp_path / "root")
    _killed_build(root, tmp_path / "pool", monkeypatch)
    time.sleep(0.01)  # a new mtime even on coarse clocks
    CHANGES[change](root)
    pool = Pool.build(root, tmp_path / "pool", workers=1, shard_episodes=1)
    fresh = Pool.build(root, tmp_path / "fresh", workers=1, shard_episodes=1)
    assert store_bytes(pool.path) == store_bytes(fresh.path)
    assert len(set(pool.column("path"))) == pool.n_episodes  # no duplicates
    assert "since the interrupted build" in caplog.text


def test_a_changed_file_rebuilds_a_finished_pool(tmp_path, caplog):
    root = _root(tmp_path / "root")
    Pool.build(root, tmp_path / "pool", workers=1)
    shutil.copy(EGODEX / "open_close/1.hdf5", root / "open_close/3.hdf5")
    pool = Pool.build(root, tmp_path / "pool", workers=1)
    fresh = Pool.build(root, tmp_path / "fresh", workers=1)
    assert store_bytes(pool.path) == store_bytes(fresh.path)
    assert "1 changed (first: open_close/3.hdf5)" in caplog.text


def test_a_failed_rebuild_keeps_the_good_pool(tmp_path, capsys):
    root = _root(tmp_path / "root")
    good = Pool.build(root, tmp_path / "pool", workers=1)
    before = store_bytes(good.path)
    for p in root.rglob("*.hdf5"):
        p.write_bytes(b"damaged")
    code, _, err = cli(capsys, "pool", "build", root, "--out", tmp_path / "pool", "--workers", "1")
    assert code == 2 and "no episode could be read" in one_line_error(err)
    assert store_bytes(tmp_path / "pool") == before
    Pool.open(tmp_path / "pool")


def test_an_interrupted_swap_is_recovered(tmp_path):
    root = _root(tmp_path / "root", EPS[:2])
    pool = Pool.build(root, tmp_path / "pool", workers=1)
    before = store_bytes(pool.path)
    (tmp_path / "pool").rename(tmp_path / ".pool.old")  # killed between the two renames
    again = Pool.build(root, tmp_path / "pool", workers=1)
    assert store_bytes(again.path) == before and not (tmp_path / ".pool.old").exists()


@pytest.fixture(scope="module")
def stores(tmp_path_factory, real_pool, g1_store):
    return real_pool, g1_store


def _quick(**kw) -> MineConfig:
    return MineConfig(stages=("recall", "rank"), anchor_stride=200, **kw)


def test_identical_mine_rerun_keeps_the_finished_run(stores, tmp_path):
    pool, robot = stores
    mine(robot, pool, tmp_path / "run", _quick())
    st = (tmp_path / "run/mined.parquet").stat()
    again = mine(robot, pool, tmp_path / "run", _quick())
    st2 = (tmp_path / "run/mined.parquet").stat()
    assert (st.st_ino, st.st_mtime_ns) == (st2.st_ino, st2.st_mtime_ns)
    assert again == Run.open(tmp_path / "run").info


def test_a_killed_rerun_with_another_config_keeps_the_old_run(stores, tmp_path, monkeypatch):
    pool, robot = stores
    mine(robot, pool, tmp_path / "run", _quick())
    before = store_bytes(tmp_path / "run")
    import simdex.cascade.mine as m

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(m, "publish_run", boom)
    with pytest.raises(KeyboardInterrupt):
        mine(robot, pool, tmp_path / "run", _quick(per_anchor=3))
    after = {k: v for k, v in store_bytes(tmp_path / "run").items() if not k.startswith("_")}
    assert after == before
    assert Run.open(tmp_path / "run").info["config"]["per_anchor"] == 10


@pytest.mark.parametrize("verb", ["pool", "robot", "run"])
def test_refuses_to_overwrite_another_kind(stores, tmp_path, capsys, verb):
    pool, robot = stores
    target = shutil.copytree(robot.path if verb == "pool" else pool.path, tmp_path / "target")
    before = store_bytes(target)
    if verb == "pool":
        argv = ["pool", "build", EGODEX, "--out", target]
    elif verb == "robot":
        argv = ["robot", "import", robot.manifest["source_root"], "--embodiment", "g1_inspire",
                "--out", target]
    else:
        argv = ["mine", "--robot", robot.path, "--pool", pool.path, "--out", target]
    code, _, err = cli(capsys, *argv)
    assert code == 2 and "refusing to overwrite" in one_line_error(err)
    assert store_bytes(target) == before


def test_refuses_a_folder_of_unrelated_files_unless_overwrite(tmp_path, capsys):
    root = _root(tmp_path / "root", EPS[:2])
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine/thesis.tex").write_text("precious")
    code, _, err = cli(capsys, "pool", "build", root, "--out", tmp_path / "mine")
    assert code == 2 and "thesis.tex" in one_line_error(err)
    assert (tmp_path / "mine/thesis.tex").read_text() == "precious"


def test_overwrite_replaces_a_robot_store_without_leftovers(stores, tmp_path, capsys):
    _, robot = stores
    target = shutil.copytree(robot.path, tmp_path / "target")
    root = _root(tmp_path / "root", EPS[:2])
    code, _, err = cli(capsys, "pool", "build", root, "--out", target, "--overwrite",
                       "--workers", "1")
    assert code == 0, err
    assert not (target / "frames/robot.npy").exists() and not (target / "frames/mask.npy").exists()
    assert Pool.open(target).n_episodes == 2


def test_a_second_writer_is_told_who_holds_the_output(stores, tmp_path, capsys):
    pool, robot = stores
    lock = Lock(tmp_path / "run")
    lock.acquire()
    try:
        code, _, err = cli(capsys, "mine", "--robot", robot.path, "--pool", pool.path,
                           "--out", tmp_path / "run")
    finally:
        lock.release()
    line = one_line_error(err)
    assert code == 2 and f"in use by pid {os.getpid()}" in line


TAMPER = {
    "flipped_action": (lambda p: flip(p / "frames/action.npy"), "action.npy: checksum mismatch"),
    "flipped_episodes": (lambda p: flip(p / "episodes.parquet", 40),
                         "episodes.parquet: checksum mismatch"),
    "truncated_valid": (lambda p: (p / "frames/valid.npy").write_bytes(
        (p / "frames/valid.npy").read_bytes()[:-7]), "valid.npy: "),
    "missing_start": (lambda p: (p / "samples/start.npy").unlink(), "start.npy: missing"),
    "manifest_corrupt": (lambda p: (p / "manifest.json").write_text("{"), "unreadable manifest"),
    "manifest_a_list": (lambda p: (p / "manifest.json").write_text("[]"), "a JSON list"),
    "manifest_other_format": (lambda p: (p / "manifest.json").write_text('{"format": "x"}'),
                              "format 'x'"),
}


@pytest.mark.parametrize("case", sorted(TAMPER))
def test_tampered_store_is_one_line_naming_the_file(stores, tmp_path, capsys, case):
    pool, robot = stores
    copy = shutil.copytree(pool.path, tmp_path / "pool")
    damage, fragment = TAMPER[case]
    damage(copy)
    for argv in (["pool", "info", copy], ["verify", copy],
                 ["mine", "--robot", robot.path, "--pool", copy, "--out", tmp_path / "run"]):
        code, _, err = cli(capsys, *argv)
        assert code == 2 and fragment in one_line_error(err), (argv, err)
    assert not (tmp_path / "run").exists()


RUN_TAMPER = {
    "mined_flipped": (lambda p: flip(p / "mined.parquet", 40), "mined.parquet: checksum"),
    "candidates_truncated": (lambda p: (p / "candidates.parquet").write_bytes(b"PAR1"),
                             "candidates.parquet: 4 bytes"),
    "run_json_corrupt": (lambda p: (p / "run.json").write_text("{"), "run.json: unreadable"),
    "run_json_foreign": (lambda p: (p / "run.json").write_text('{"a": 1}'),
                         "not a simdex run description"),
}


@pytest.fixture(scope="module")
def finished_run(stores, tmp_path_factory):
    pool, robot = stores
    out = tmp_path_factory.mktemp("run") / "run"
    mine(robot, pool, out, _quick())
    return out


@pytest.mark.parametrize("case", sorted(RUN_TAMPER))
def test_tampered_run_is_one_line_naming_the_file(finished_run, tmp_path, capsys, case):
    run = shutil.copytree(finished_run, tmp_path / "run")
    damage, fragment = RUN_TAMPER[case]
    damage(run)
    for argv in (["verify", run], ["report", run, "--out", tmp_path / "report"]):
        code, _, err = cli(capsys, *argv)
        assert code == 2 and fragment in one_line_error(err), (argv, err)


def test_verify_passes_good_stores_and_runs(stores, finished_run, capsys):
    pool, robot = stores
    code, out, err = cli(capsys, "verify", pool.path, robot.path, finished_run)
    assert code == 0, err
    assert out.count(": ok") == 3


def test_disk_full_before_assembly_stops_cleanly_and_resumes(tmp_path, capsys, monkeypatch):
    import collections

    import simdex.outdir

    root = _root(tmp_path / "root", EPS[:2])
    usage = collections.namedtuple("usage", "total used free")
    with monkeypatch.context() as m:
        m.setattr(simdex.outdir.shutil, "disk_usage", lambda p: usage(10**9, 10**9, 1 << 20))
        code, _, err = cli(capsys, "pool", "build", root, "--out", tmp_path / "pool",
                           "--workers", "1")
    assert code == 2 and "not enough disk space" in one_line_error(err)
    assert len(list(tmp_path.glob(".pool.partial/_shards/*/_DONE"))) == 1
    pool = Pool.build(root, tmp_path / "pool", workers=1)
    assert store_bytes(pool.path) == store_bytes(Pool.build(root, tmp_path / "ref").path)


def test_disk_full_during_assembly_is_an_error_not_sigbus(tmp_path):
    """A real full file system (a 1 MiB tmpfs): ENOSPC at allocation, one clear error. Where
    mounting is not allowed, a file-size limit (RLIMIT_FSIZE) plays the full disk instead."""
    part = tmp_path / "part.npy"
    np.save(part, np.zeros((1 << 20, 2), np.float16))  # 4 MiB
    mnt = tmp_path / "small"
    mnt.mkdir()
    code = ("from pathlib import Path; from simdex.store import _concat_npy; "
            f"_concat_npy([Path({str(part)!r})], Path({str(mnt)!r}) / 'frames' / 'action.npy')")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                             capture_output=True).returncode == 0
    try:
        def limit():
            if not mounted:
                import resource

                resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))

        r = subprocess.run([sys.executable, "-c", code], preexec_fn=limit, capture_output=True,
                           text=True, timeout=120)
        left = sorted(p.name for p in (mnt / "frames").glob("*"))  # before the tmpfs goes
    finally:
        if mounted:
            subprocess.run(["umount", str(mnt)])
    assert r.returncode == 1 and r.returncode != -signal.SIGBUS, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert "DiskFullError" in last and "action.npy.tmp: " in last and "bytes needed" in last, last
    assert ("no space left on device" if mounted else "file-size limit") in last, last
    assert left == [], f"temporary files left behind: {left}"


def test_workers_die_with_a_killed_build(tmp_path):
    root = copy_episodes(tmp_path / "root", [p.relative_to(EGODEX).as_posix()
                                              for p in EGODEX.rglob("*.hdf5")])
    mark = uuid.uuid4().hex
    code = ("from simdex.pool import Pool; "
            f"Pool.build({str(root)!r}, {str(tmp_path / 'pool')!r}, workers=2, "
            "shard_episodes=1)")
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "SIMDEX_MARK": mark})

    def marked() -> list[int]:
        out = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and int(d.name) != proc.pid:
                try:
                    if f"SIMDEX_MARK={mark}".encode() in (d / "environ").read_bytes():
                        out.append(int(d.name))
                except OSError:
                    pass
        return out

    deadline = time.time() + 120
    while time.time() < deadline and len(marked()) < 2:
        time.sleep(0.1)
    assert len(marked()) >= 2, "no workers started"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and marked():
        time.sleep(0.1)
    assert marked() == []


def test_store_open_raises_store_error_not_tracebacks(tmp_path):
    (tmp_path / "f").write_text("a file")
    with pytest.raises(StoreError, match="no such store directory"):
        Pool.open(tmp_path / "f")
    with pytest.raises(SimdexError, match="not a directory"):
        Pool.build(EGODEX, tmp_path / "f")


def _on_a_small_disk(tmp_path: Path, argv, size: int, fsize: int):
    """``simdex ARGV(mount)`` in a subprocess writing to a real full file system (a ``size``-byte
    tmpfs) or, where mounting is not allowed, under a file-size limit of ``fsize`` bytes.
    Returns (completed process, mounted, temporary files left under the mount)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                             capture_output=True).returncode == 0

    def limit():
        if not mounted:
            import resource

            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    try:
        r = subprocess.run([sys.executable, "-m", "simdex", *map(str, argv(mnt))],
                           preexec_fn=limit, capture_output=True, text=True, timeout=300)
        left = sorted(p.name for p in mnt.rglob("*") if ".tmp" in p.name)
    finally:
        if mounted:
            subprocess.run(["umount", str(mnt)])
    return r, mounted, left


def _disk_full_line(r, mounted: bool, where: str) -> str:
    assert r.returncode == 2, r.stderr[-2000:]
    line = one_line_error(r.stderr)
    want = "no space left on device writing " if mounted else "file-size limit was reached writing "
    assert want in line and where in line and "bytes needed" in line, line
    return line


def test_disk_full_while_writing_shards_names_the_file(tmp_path):
    root = _root(tmp_path / "root", EPS[2:3])
    r, mounted, left = _on_a_small_disk(
        tmp_path, lambda m: ["pool", "build", root, "--out", m / "pool", "--workers", "1"],
        size=8 << 10, fsize=1 << 10)
    _disk_full_line(r, mounted, "/.pool.partial/_shards/000000/")
    assert left == []


def test_disk_full_during_mine_names_the_file_and_leaves_no_temporary_files(stores, tmp_path):
    """Stage III's flow cache fills the disk: one line naming the cache file; none of the
    workers' ``.pairs.npy.tmp-PID`` files stay behind."""
    pool, robot = stores
    r, mounted, left = _on_a_small_disk(
        tmp_path, lambda m: ["mine", "--robot", robot.path, "--pool", pool.path, "--out",
                             m / "run", "--anchor-stride", "400", "--batch", "8"],
        size=100 << 10, fsize=100 << 10)
    line = _disk_full_line(r, mounted, "/run/")
    if mounted:  # under a file-size limit, whichever file is first to pass it fails
        assert "/run/flow_cache/" in line and ".pairs.npy" in line, line
    assert left == []


def test_full_index_dir_falls_back_to_memory_and_leaves_nothing(stores, tmp_path):
    """The pose index cannot be written (--index-dir on a full disk): mine says why, builds it
    in memory and finishes; no half-written index set (memory maps included) stays behind."""
    pool, robot = stores
    r, mounted, left = _on_a_small_disk(
        tmp_path, lambda m: ["mine", "--robot", robot.path, "--pool", pool.path, "--out",
                             tmp_path / "run", "--stages", "recall,rank", "--anchor-stride",
                             "400", "--index-dir", m / "idx"],
        size=8 << 10, fsize=8 << 10)
    assert left == [] and not list((tmp_path / "small").glob("idx/.*"))
    if mounted:
        assert r.returncode == 0, r.stderr[-2000:]
        assert "cannot write the pose index there (no space left on device writing" in r.stderr
        assert (tmp_path / "run/mined.parquet").is_file()
    else:  # the file-size limit holds for the run's own files too: any stop is one line
        assert r.returncode == 0 or "file-size limit was reached" in one_line_error(r.stderr)


def test_disk_full_while_saving_a_checkpoint_names_the_file(stores, tmp_path):
    _, robot = stores
    r, mounted, left = _on_a_small_disk(
        tmp_path, lambda m: ["train", "--robot", robot.path, "--out", m / "model", "--steps",
                             "2", "--checkpoint-every", "2", "--batch-size", "8"],
        size=64 << 10, fsize=64 << 10)
    line = _disk_full_line(r, mounted, "/model/")
    assert "model.safetensors" in line or not mounted, line
    assert left == []
