"""Helpers of the fault suite: run a CLI verb in-process, read a store's bytes, damage files."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

from conftest import EGODEX, G1, copy_episodes  # noqa: E402
from test_lerobot import copy_v21  # noqa: E402

from simdex.cli import main  # noqa: E402

GOOD = ["lock_unlock_key/9", "vertical_pick_place/49"]
"""The smallest real episode (22 frames) and the smallest with a window (32 frames: a pool of
them has samples, which a build requires): every damaged root also holds them, and they must
survive."""

__all__ = ["EGODEX", "G1", "GOOD", "cli", "copy_episodes", "copy_v21", "store_bytes", "flip"]


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    """``simdex ARGV`` in this process: (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse usage errors
        code = e.code if isinstance(e.code, int) else 2
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str) -> str:
    """The single error line of a failed command (asserts there is exactly one, no traceback)."""
    lines = [x for x in err.splitlines() if x.strip()]
    assert "Traceback" not in err, err
    errors = [x for x in lines if "error:" in x]
    assert len(errors) == 1, err
    return errors[0]


def store_bytes(path: Path) -> dict[str, bytes]:
    """Every file of a store or run, by relative path."""
    return {p.relative_to(path).as_posix(): p.read_bytes()
            for p in sorted(Path(path).rglob("*")) if p.is_file()}


def flip(path: Path, offset: int | None = None) -> None:
    """Flip one byte of a file (in the middle by default)."""
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def good_root(dst: Path) -> Path:
    return copy_episodes(dst, [g + ".hdf5" for g in GOOD])


def copytree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst
