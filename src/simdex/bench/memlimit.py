"""Run part of a benchmark with a hard memory limit: a Linux memory cgroup of its own.

A process's resident set counts the pages of memory-mapped files it has touched (the pose
indexes, the pool's arrays), which the kernel can drop and read again at any time, so the
peak resident set overstates what a machine must have. The measure that answers "does it run
on a machine with N GiB?" is to run it with only N GiB: in a cgroup whose limit covers
anonymous memory *and* the page cache its reads bring in, and to time it there.

    >>> with MemoryLimit(8 * 2**30) as lim:      # doctest: +SKIP
    ...     mine(...)
    >>> lim.peak_bytes, lim.oom_kills           # doctest: +SKIP

Both cgroup versions are handled (v2: ``memory.max`` / ``memory.peak``; v1:
``memory.limit_in_bytes`` / ``memory.max_usage_in_bytes``). Creating a cgroup needs write
access to the hierarchy (root in a container); :func:`available` says whether it can be done.
"""

from __future__ import annotations

import os
from pathlib import Path

from simdex.errors import SimdexError

ROOT = Path("/sys/fs/cgroup")


def _hierarchy() -> tuple[Path, int] | None:
    """The directory new memory cgroups go under, and the cgroup version; None if neither."""
    if (ROOT / "cgroup.controllers").exists() and "memory" in \
            (ROOT / "cgroup.controllers").read_text().split():
        return ROOT, 2
    if (ROOT / "memory" / "memory.limit_in_bytes").exists():
        return ROOT / "memory", 1
    return None


def available() -> bool:
    """Whether this process may create a memory cgroup here."""
    h = _hierarchy()
    return h is not None and os.access(h[0], os.W_OK)


class MemoryLimit:
    """Move this process (and the workers it starts later) into a new cgroup capped at
    ``limit_bytes``; on exit move it back and remove the cgroup.

    Attributes (after exit)
    -----------------------
    peak_bytes : the cgroup's peak usage, anonymous memory and page cache together
    oom_kills : processes the kernel killed for memory in the cgroup (0 when none)
    limit_hits : times usage reached the limit and the kernel reclaimed (v1's failcnt; v2's
        ``max`` events)
    """

    def __init__(self, limit_bytes: int, name: str | None = None,
                 evict: list[Path] | tuple = (), drop_system_cache: bool = False,
                 join: bool = True):
        h = _hierarchy()
        if h is None or not os.access(h[0], os.W_OK):
            raise SimdexError(f"{ROOT}: no writable memory cgroup hierarchy; a memory limit "
                              "needs cgroup v1 or v2 with write access (root)")
        self.base, self.version = h
        self.limit = int(limit_bytes)
        self.path = self.base / (name or f"simdex-bench-{os.getpid()}")
        self.peak_bytes = 0
        self.oom_kills = 0
        self.limit_hits = 0
        self._home: Path | None = None
        self.evict = [Path(x) for x in evict]
        self.drop_system_cache = drop_system_cache  # the whole machine's page cache (root)
        self.join = join  # False: only the processes started by :meth:`command` run inside

    def _file(self, v1: str, v2: str) -> Path:
        return self.path / (v1 if self.version == 1 else v2)

    def __enter__(self) -> MemoryLimit:
        self.path.mkdir(exist_ok=True)
        self._file("memory.limit_in_bytes", "memory.max").write_text(str(self.limit))
        if self.version == 1:
            swap = self.path / "memory.memsw.limit_in_bytes"
            if swap.exists():  # no swapping around the limit either
                try:
                    swap.write_text(str(self.limit))
                except OSError:
                    pass
        self._home = self._current()
        # pages already cached were charged to another cgroup and would not count here
        for root in self.evict:
            drop_cached(root)
        if self.drop_system_cache:
            drop_page_cache()
        if self.join:
            (self.path / "cgroup.procs").write_text(str(os.getpid()))
        return self

    def command(self, argv: list[str]) -> list[str]:
        """``argv`` run inside the cgroup: a shell that moves itself in, then ``exec``s it, so
        the command's every page is charged here and the caller's are not (a measurement of
        that command alone, as ``systemd-run -p MemoryMax=…`` would make it)."""
        return ["/bin/sh", "-c", 'echo $$ > "$0" && exec "$@"',
                str(self.path / "cgroup.procs"), *argv]

    def _current(self) -> Path:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            hid, controllers, rel = line.split(":", 2)
            if (self.version == 2 and hid == "0") or \
                    (self.version == 1 and "memory" in controllers.split(",")):
                return self.base / rel.lstrip("/")
        return self.base

    def read(self) -> None:
        """Update :attr:`peak_bytes`, :attr:`oom_kills` and :attr:`limit_hits`."""
        peak = self._file("memory.max_usage_in_bytes", "memory.peak")
        self.peak_bytes = int(peak.read_text()) if peak.exists() else 0
        if self.version == 1:
            self.limit_hits = int((self.path / "memory.failcnt").read_text())
            text = (self.path / "memory.oom_control").read_text()
        else:
            text = (self.path / "memory.events").read_text()
            ev = dict(line.split() for line in text.splitlines())
            self.limit_hits = int(ev.get("max", 0))
        for line in text.splitlines():
            key, _, val = line.partition(" ")
            if key == "oom_kill":
                self.oom_kills = int(val)

    def __exit__(self, *exc) -> None:
        self.read()
        if self.join:  # back where this process came from
            home = self._home or self.base
            try:
                (home / "cgroup.procs").write_text(str(os.getpid()))
            except OSError:
                (self.base / "cgroup.procs").write_text(str(os.getpid()))
        try:
            self.path.rmdir()
        except OSError:
            pass  # a worker still inside; the empty cgroup is left for the system


def drop_cached(root: Path) -> int:
    """Ask the kernel to drop the cached pages of every file under ``root`` (a file or a
    directory; ``posix_fadvise(DONTNEED)``, so only clean pages no process has mapped go).
    Returns the bytes of the files advised."""
    root = Path(root)
    files = [root] if root.is_file() else [f for f in root.rglob("*") if f.is_file()]
    total = 0
    for f in files:
        try:
            fd = os.open(f, os.O_RDONLY)
        except OSError:
            continue
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            total += os.fstat(fd).st_size
        finally:
            os.close(fd)
    return total


def drop_page_cache() -> bool:
    """Drop the system's clean, unmapped page cache (``/proc/sys/vm/drop_caches``, root), so a
    measured run starts cold; False where that is not allowed (the per-file advice stands)."""
    os.sync()
    try:
        Path("/proc/sys/vm/drop_caches").write_text("1")
    except OSError:
        return False
    return True
