"""Output directories that never lose finished work: locks, kind checks, staged replacement.

Every verb that writes a store or a run goes through :func:`claim`:

- **one writer**: an exclusive lock beside the output (``.<name>.lock``, ``flock``; released by
  the kernel if the process dies, even by ``kill -9``). A second writer is refused with the
  holder's pid, host, start time and command;
- **no foreign overwrite**: a directory that holds another kind of store or run, or files simdex
  did not write, is refused unless ``overwrite`` is set;
- **replace, never destroy**: stores are built in a staging directory beside the output
  (``.<name>.partial``, which also holds the resumable shards) and swapped into place at the end
  with one ``rename``; the old store stays readable until that moment.

    >>> with claim("out/pool", "pool") as staging:               # doctest: +SKIP
    ...     build_into(staging)
    ...     swap_into_place(staging, Path("out/pool"))
"""

from __future__ import annotations

import ctypes
import datetime as _dt
import json
import logging
import os
import shutil
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from simdex.errors import SimdexError

log = logging.getLogger(__name__)

# Files simdex itself leaves in a store or run directory, besides the kind's own.
_OURS = {"manifest.json", "episodes.parquet", "errors.parquet", "instructions.parquet",
         "embeddings.npy", "frames", "samples", "_shards", "build.json", "run.json",
         "candidates.parquet", "mined.parquet", "_work", "flow_cache", "wall.json", "indexes",
         "curation.json"}


def staging_dir(out: Path) -> Path:
    """Where a store is built before it replaces ``out``: ``<parent>/.<name>.partial``."""
    out = Path(out)
    return out.parent / f".{out.name}.partial"


def _old_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.old"


def describe(path: Path) -> str | None:
    """What simdex output ``path`` holds: 'pool', 'robot' (stores), 'run', or None if it
    holds nothing of simdex's (absent, empty, or unrelated files: see :func:`foreign_files`)."""
    path = Path(path)
    m = path / "manifest.json"
    if m.is_file():
        try:
            kind = json.loads(m.read_text()).get("kind")
        except (OSError, ValueError, AttributeError):
            return "unreadable store"
        return str(kind) if kind in ("pool", "robot") else "unknown store"
    if any((path / f).is_file() for f in ("run.json", "_work/ident.json", "mined.parquet")):
        return "run"
    return None


def foreign_files(path: Path) -> list[str]:
    """Entries of ``path`` that simdex did not write (sorted; empty for a missing directory)."""
    path = Path(path)
    if not path.is_dir():
        return []
    return sorted(p.name for p in path.iterdir()
                  if p.name not in _OURS and not p.name.startswith("."))


def check_target(out: Path, kind: str, overwrite: bool = False) -> None:
    """Refuse to write a ``kind`` ('pool', 'robot' or 'run') into ``out`` when it holds something
    else; ``overwrite`` lifts the refusal (the old contents are then replaced)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SimdexError(f"{out}: exists and is not a directory (stopped)")
    if overwrite or not out.exists():
        return
    held = describe(out)
    if held is not None and held != kind:
        raise SimdexError(f"{out}: holds a {held} {'store' if held in ('pool', 'robot') else ''}"
                          .rstrip() + f", not a {kind}; refusing to overwrite it (stopped; "
                          "choose another --out, or pass --overwrite)")
    extra = foreign_files(out)
    if extra:
        shown = ", ".join(extra[:3]) + (f" and {len(extra) - 3} more" if len(extra) > 3 else "")
        raise SimdexError(f"{out}: holds files simdex did not write ({shown}); refusing to "
                          "write there (stopped; choose another --out, or pass --overwrite)")


class Lock:
    """An exclusive ``flock`` on ``<parent>/.<name>.lock``, with the holder written inside."""

    def __init__(self, out: Path):
        out = Path(out)
        self.path = out.parent / f".{out.name}.lock"
        self.fd: int | None = None

    def acquire(self) -> None:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
            os.close(fd)
            try:
                h = json.loads(holder)
                who = (f"pid {h['pid']} on {h['host']} since {h['started']}: "
                       f"{h['command']}")
            except (ValueError, KeyError, TypeError):
                who = "another process"
            raise SimdexError(f"{self.path.parent / self.path.name[1:-5]}: in use by {who} "
                              "(stopped; wait for it, or stop it)") from None
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": _dt.datetime.now().isoformat(timespec="seconds"),
                "command": " ".join(sys.argv)[:500]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock; the file stays (unlinking would race)
            self.fd = None


@contextmanager
def claim(out: str | Path, kind: str, overwrite: bool = False) -> Iterator[Path]:
    """Lock ``out``, check what it holds, recover an interrupted swap; yields the staging path.

    A run is written in place, not swapped in: with ``overwrite``, whatever else ``out`` held
    is removed once the body has finished (the old contents stay until then), so the run
    directory holds nothing unknown (:func:`clear_non_run`)."""
    out = Path(out)
    lock = Lock(out)
    lock.acquire()
    try:
        recover_swap(out)
        check_target(out, kind, overwrite)
        yield staging_dir(out)
        if kind == "run" and overwrite:
            clear_non_run(out)
    finally:
        lock.release()


def clear_non_run(out: Path) -> list[str]:
    """Remove every entry of the run directory ``out`` that is not a run's own (its tables, the
    files its ``run.json`` lists and :attr:`simdex.cascade.run.Run.KNOWN`), hidden ones
    included; returns their names."""
    from simdex.cascade.run import Run

    out = Path(out)
    if not out.is_dir():
        return []
    try:
        listed = json.loads((out / "run.json").read_text()).get("files", {})
    except (OSError, ValueError, AttributeError):
        listed = {}
    listed = listed if isinstance(listed, dict) else {}
    own = set(Run.TABLES) | set(Run.KNOWN) | {Path(f).parts[0] for f in listed}
    gone = sorted(p.name for p in out.iterdir() if p.name not in own)
    for name in gone:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    if gone:
        log.info("%s: removed what --overwrite replaced: %s", out, ", ".join(gone))
    return gone


def recover_swap(out: Path) -> None:
    """A kill between the two renames of a swap without ``RENAME_EXCHANGE`` leaves ``out``
    missing and the old store at ``.<name>.old``: put it back. A leftover ``.old`` beside a
    present ``out`` is the remains of a finished swap: remove it."""
    old = _old_dir(out)
    if not old.exists():
        return
    if not out.exists():
        old.rename(out)
        log.warning("%s: restored the previous store after an interrupted swap", out)
    else:
        shutil.rmtree(old, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically exchange two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False if not here."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0


def swap_into_place(staging: Path, out: Path, keep: tuple[str, ...] = ()) -> None:
    """Make the finished ``staging`` directory ``out``; the previous ``out`` (if any) is readable
    until this call and removed after it. Entries named in ``keep`` move over from the old one."""
    staging, out = Path(staging), Path(out)
    if out.exists():
        for name in keep:
            if (out / name).exists() and not (staging / name).exists():
                (out / name).rename(staging / name)
        if _exchange(staging, out):
            shutil.rmtree(staging, ignore_errors=True)  # now the old store
            return
        old = _old_dir(out)
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging.rename(out)


def ensure_free_space(directory: Path, needed: int, what: str) -> None:
    """Stop before writing ``needed`` bytes into ``directory`` if the file system lacks them."""
    directory = Path(directory)
    probe = directory
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    margin = 64 << 20
    if needed + margin > free:
        raise SimdexError(f"{directory}: not enough disk space for {what}: needs "
                          f"{_size(needed + margin)}, {_size(free)} free (stopped before "
                          "writing; finished shards are kept and a rerun resumes)")


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"
