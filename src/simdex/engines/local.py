"""Executors that run a job's units of work: the same units on one machine or on a cluster.

A unit of work is a picklable function applied to one item (for example "one shard of episodes
→ one shard of the store"). ``map`` returns results in item order whatever the completion order,
so outputs never depend on the number of workers.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

log = logging.getLogger(__name__)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else os.cpu_count() or 1)


def die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when its parent is gone, even after ``kill -9``
    (Linux: the kernel's parent-death signal; elsewhere a watchdog thread polling the parent)."""
    import signal
    import threading
    import time

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="simdex-parent-watch", daemon=True).start()


class LocalEngine:
    """Run units in a local process pool (``workers=1`` runs them in this process)."""

    name = "local"

    def __init__(self, workers: int | None = None):
        self.workers = workers or default_workers()

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            progress: Callable[[int], None] | None = None) -> list[Any]:
        items = list(items)
        results: list[Any] = [None] * len(items)
        if self.workers <= 1 or len(items) <= 1:
            for i, item in enumerate(items):
                results[i] = fn(item)
                if progress:
                    progress(1)
            return results
        # spawn, not fork: workers may import torch/faiss, which are not fork-safe.
        import multiprocessing as mp

        with ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                 initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                if progress:
                    progress(1)
        return results


def get_engine(name: str = "local", workers: int | None = None, address: str | None = None):
    """The engine called ``name`` ("local" or "ray")."""
    if name == "local":
        return LocalEngine(workers)
    if name == "ray":
        from simdex.engines.ray import RayEngine  # optional extra

        return RayEngine(workers=workers, address=address)
    from simdex.errors import SimdexError

    raise SimdexError(f"unknown engine {name!r}: use 'local' or 'ray'")


def chunks(items: Iterable[Any], size: int) -> list[list[Any]]:
    items = list(items)
    return [items[i:i + size] for i in range(0, len(items), size)]
