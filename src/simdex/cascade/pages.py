"""Unmap the pool pages a batch is done with (``madvise(MADV_DONTNEED)``), for runs inside a
memory limit.

Stage II gathers its candidates' rows of the pool's ``action``, ``wrist`` and ``valid``
arrays, memory-mapped read-only: random pages, most read by one batch only. While they stay
mapped, the kernel treats them as in use (a mapped page's accessed bit gives it another round
on the active list), so under a memory cgroup they compete with the pose index's pages, which
every batch reads again. Unmapping them after each batch leaves them in the page cache, clean
and unmapped, the first the kernel reclaims; a later read maps them again (from the cache, or
from the file if they went). The data read never changes, so neither does a result.

Off unless ``SIMDEX_RELEASE_POOL_PAGES=1`` (a measurement switch: ``simdex bench mine --full``
runs are timed with and without it).
"""

from __future__ import annotations

import mmap
import os

import numpy as np

STAGE2_ARRAYS = ("action", "wrist", "valid")
"""The pool arrays Stage II's gathers read (:func:`simdex.cascade.ranking.motion_features`)."""
GATHERED = STAGE2_ARRAYS + ("sample_start", "sample_valid", "sample_episode")
"""Every pool array a mining batch reads at its candidates' rows, in no order of the file's."""


def _mmaps(store, names: tuple[str, ...]):
    for name in names:
        arr = getattr(store, name, None)
        mm = getattr(arr, "_mmap", None) if isinstance(arr, np.memmap) else None
        if isinstance(mm, mmap.mmap) and hasattr(mm, "madvise"):
            yield mm


def advise_random(store, names: tuple[str, ...] = GATHERED) -> int:
    """Tell the kernel that ``store``'s memory-mapped arrays ``names`` are read at random
    (``madvise(MADV_RANDOM)``): a page fault then reads that page, not the block device's
    read-ahead window around it. Stage II gathers 31-frame windows (about 3 KB) of candidates
    spread over the whole pool; with the default read-around (``read_ahead_kb``, 8 MiB on this
    machine) each of them read megabytes that a memory limit evicted before they were used
    (a 32M pool inside 8 GiB: 450-750 MB/s read, 80 s per batch of 8,192 anchors). Results
    never change. Returns the bytes of mappings advised."""
    total = 0
    for mm in _mmaps(store, names):
        mm.madvise(mmap.MADV_RANDOM)
        total += len(mm)
    return total


def enabled() -> bool:
    """Whether ``SIMDEX_RELEASE_POOL_PAGES`` asks for the release (``1``)."""
    return os.environ.get("SIMDEX_RELEASE_POOL_PAGES", "") == "1"


def release(store, names: tuple[str, ...] = STAGE2_ARRAYS) -> int:
    """Unmap the resident pages of ``store``'s memory-mapped arrays ``names`` from this
    process (their file stays in the page cache); returns the bytes of mappings advised."""
    total = 0
    for mm in _mmaps(store, names):
        mm.madvise(mmap.MADV_DONTNEED)
        total += len(mm)
    return total
