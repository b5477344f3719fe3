"""Helpers shared by CLI verbs: progress bars and tables (only the CLI prints)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager


@contextmanager
def progress_bar(description: str) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar; yields ``update(done, total)``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), transient=False) as prog:
        task = prog.add_task(description, total=None)

        def update(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        yield update


def add_engine_args(p) -> None:
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: all cores)")
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="where units of work run (default local)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address for --engine ray (default: start a local instance)")


def engine_from_args(args):
    from simdex.engines.local import get_engine

    return get_engine(args.engine, workers=args.workers, address=args.address)
