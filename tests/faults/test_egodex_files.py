"""Fault family 1: bad EgoDex files. One build over a root holding every kind of damage next to
two good episodes: each bad file is reported with its reason and skipped (or its bad frames made
invalid), nothing hangs, and the good episodes come out byte for byte as from a clean root."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from _faults import EGODEX, GOOD, good_root

from simdex.pool import Pool

SRC = EGODEX / "lock_unlock_key/9.hdf5"


def _copy(root: Path, rel: str) -> Path:
    p = root / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(SRC, p)
    return p


def _set(root: Path, rel: str, fn) -> None:
    with h5py.File(_copy(root, rel), "r+") as f:
        fn(f)


def _replace(f, name: str, data) -> None:
    del f[name]
    f[name] = data


def _tips(f, value) -> None:
    t = f["transforms/rightIndexFingerTip"][()]
    t[10:14, 0, 3] = value
    f["transforms/rightIndexFingerTip"][...] = t


# path -> (how to damage a copy of a real episode, fragment of the reported reason)
CASES = {
    "bad/zero_frames.hdf5": (lambda r, p: _set(r, p, lambda f: [
        _replace(f, f"transforms/{k}", np.zeros((0, 4, 4), np.float32))
        for k in list(f["transforms"])]), "0 frames"),
    "bad/scalar_transform.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "transforms/hip", np.float32(1.0))), "transforms/hip has shape ()"),
    "bad/matrix_3x3.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "transforms/leftHand", np.zeros((f["transforms/hip"].shape[0], 3, 3), np.float32))),
        "transforms/leftHand has shape"),
    "bad/frame_count_mismatch.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "transforms/rightHand", f["transforms/rightHand"][:-5])), "transforms/rightHand has"),
    "bad/opaque_attr.hdf5": (lambda r, p: _set(r, p, lambda f: f.attrs.__setitem__(
        "blob", np.void(b"\x00\x01binary"))), None),  # kept: the attribute is described
    "bad/bytes_attr.hdf5": (lambda r, p: _set(r, p, lambda f: f.attrs.__setitem__(
        "note", np.bytes_(b"\xff\xfe not utf-8"))), None),
    "bad/tips_1e30.hdf5": (lambda r, p: _set(r, p, lambda f: _tips(f, 1e30)),
                           "4 frame(s) with non-finite or out-of-range"),
    "bad/tips_inf.hdf5": (lambda r, p: _set(r, p, lambda f: _tips(f, np.inf)),
                          "4 frame(s) with non-finite or out-of-range"),
    "bad/hip_nan_everywhere.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "transforms/hip", np.full(f["transforms/hip"].shape, np.nan, np.float32))),
        "transforms/hip is non-finite"),
    "bad/missing_group.hdf5": (lambda r, p: _set(r, p, lambda f: f.__delitem__("transforms")),
                               "no 'transforms' group"),
    "bad/missing_joint.hdf5": (lambda r, p: _set(r, p, lambda f: f.__delitem__(
        "transforms/rightThumbTip")), "missing joint"),
    "bad/conf_above_one.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "confidences/leftHand", np.full(f["confidences/leftHand"].shape, 7.5, np.float32))),
        "confidences/leftHand = 7.5"),
    "bad/conf_negative.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "confidences/rightHand", -np.ones(f["confidences/rightHand"].shape, np.float32))),
        "confidences/rightHand = -1"),
    "bad/conf_shape.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "confidences/rightHand", np.ones(3, np.float32))), "confidences/rightHand has shape"),
    "bad/not_rotation.hdf5": (lambda r, p: _set(r, p, lambda f: _replace(
        f, "transforms/rightHand", f["transforms/rightHand"][()] * 3)), "not a rotation"),
    "bad/empty_instruction.hdf5": (lambda r, p: _set(r, p, lambda f: f.attrs.__setitem__(
        "llm_description", "")), "empty instruction"),
    "bad/truncated.hdf5": (lambda r, p: (r / p).write_bytes(SRC.read_bytes()[:5000]),
                           "unreadable"),
    "bad/empty_file.hdf5": (lambda r, p: (r / p).write_bytes(b""), "unreadable"),
    "bad/text_file.hdf5": (lambda r, p: (r / p).write_text("not hdf5"), "unreadable"),
    "bad/fifo.hdf5": (lambda r, p: os.mkfifo(r / p), "not a regular file (a FIFO)"),
    "bad/0.hdf5": (lambda r, p: (r / p).mkdir(), "a folder, not an episode file; skipped"),
    "bad/video_mismatch.mp4": (lambda r, p: (_copy(r, "bad/video_mismatch.hdf5"), shutil.copy(
        EGODEX / "basic_pick_and_place/0.mp4", r / p)), "video has"),
    "bad/video_garbage.mp4": (lambda r, p: (_copy(r, "bad/video_garbage.hdf5"),
                                            (r / p).write_bytes(b"\x00" * 4096)),
                              "video cannot be opened or decoded"),
}
NON_UTF8 = os.fsdecode(b"bad/name_\xff.hdf5")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("egodex_faults")
    clean = Pool.build(good_root(tmp / "clean"), tmp / "clean_pool", workers=1)
    root = good_root(tmp / "root")
    (root / "bad").mkdir()
    for rel, (damage, _) in CASES.items():
        damage(root, rel)
    shutil.copy(SRC, root / NON_UTF8)
    os.symlink(".", root / "bad" / "loop")  # a symlink loop must not hang the scan
    # kill the build if a FIFO or a loop ever hangs it again
    code = ("import sys; from simdex.pool import Pool; "
            f"Pool.build({str(root)!r}, {str(tmp / 'pool')!r}, workers=1)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
    return clean, Pool.open(tmp / "pool"), root


def _errors(pool) -> dict[str, str]:
    return dict(zip(pool.errors.column("path").to_pylist(),
                    pool.errors.column("reason").to_pylist(), strict=True))


@pytest.mark.parametrize("rel", sorted(CASES))
def test_bad_file_is_reported_with_its_reason(built, rel):
    _, pool, _ = built
    fragment = CASES[rel][1]
    errors = _errors(pool)
    paths = pool.column("path").tolist()
    if fragment is None:  # harmless damage: the episode is kept and says nothing
        assert rel in paths and rel not in errors
        meta = pool.column("metadata")[paths.index(rel)]
        assert "<opaque attribute" in meta or "\\ufffd not utf-8" in meta
        return
    assert rel in errors, sorted(errors)
    assert fragment in errors[rel], errors[rel]


def test_untracked_frames_are_invalid_and_finite(built):
    _, pool, _ = built
    paths = pool.column("path").tolist()
    for rel in ("bad/tips_1e30.hdf5", "bad/tips_inf.hdf5"):
        e = paths.index(rel)
        a, n = int(pool.column("first_frame")[e]), int(pool.column("n_frames")[e])
        right = (np.asarray(pool.valid[a:a + n]) & 2) > 0
        assert not right[10:14].any() and right[:10].any()
        assert np.isfinite(np.asarray(pool.action[a:a + n], np.float32)).all()
        assert np.isfinite(np.asarray(pool.wrist[a:a + n], np.float32)).all()


def test_non_utf8_name_fifo_and_loop_are_skipped_not_fatal(built):
    _, pool, _ = built
    errors = _errors(pool)
    assert any("name_\\xff" in p and "not valid UTF-8" in r for p, r in errors.items()), errors
    assert pool.errors.num_rows == len([c for c in CASES.values() if c[1]]) + 1


def test_good_episodes_are_byte_identical_to_a_clean_build(built):
    clean, pool, _ = built
    paths = pool.column("path").tolist()
    for rel in (g + ".hdf5" for g in GOOD):
        e, c = paths.index(rel), clean.column("path").tolist().index(rel)
        a, n = int(pool.column("first_frame")[e]), int(pool.column("n_frames")[e])
        b = int(clean.column("first_frame")[c])
        assert n == int(clean.column("n_frames")[c])
        for name in ("action", "valid", "wrist"):
            got = np.asarray(getattr(pool, name)[a:a + n])
            assert got.tobytes() == np.asarray(getattr(clean, name)[b:b + n]).tobytes(), name
    assert pq.read_table(pool.path / "errors.parquet").column_names == ["path", "reason"]


def test_unreadable_folder_and_dead_links_are_reported(tmp_path, monkeypatch):
    """A folder that cannot be listed (a permission error, injected: this suite runs as root,
    which reads everything) and links to nowhere are reported; the rest is built."""
    root = good_root(tmp_path / "root")
    shutil.copytree(root / "lock_unlock_key", root / "locked")
    os.symlink(tmp_path / "unmounted_drive", root / "part2")
    os.symlink("self", root / "self")  # a link to itself (ELOOP)
    real = os.scandir

    def scandir(path):
        if isinstance(path, str | os.PathLike) and Path(path).name == "locked":
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    pool = Pool.build(root, tmp_path / "pool", workers=1)
    errors = _errors(pool)
    assert "folder cannot be read (Permission denied)" in errors["locked"]
    assert "link cannot be followed" in errors["part2"]
    assert "link cannot be followed" in errors["self"]
    assert pool.column("path").tolist() == sorted(g + ".hdf5" for g in GOOD)
