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
    p.add_argument("--workers", type=positive_int, default=None,
                   help="worker processes (default: all cores)")
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="where units of work run (default local)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address for --engine ray (default: start a local instance)")


def engine_from_args(args):
    from simdex.engines.local import get_engine

    return get_engine(args.engine, workers=args.workers, address=args.address)


def _number(kind, minimum, name):
    """An argparse type: ``kind`` (int or float), finite, at least ``minimum``; the message names
    the value, so ``--budget -1`` is refused before any work."""
    import argparse
    import math

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {name}") from None
        if (kind is float and not math.isfinite(v)) or v < minimum:
            raise argparse.ArgumentTypeError(f"{text} is not {name}")
        return v

    parse.__name__ = name  # argparse names the type in its messages
    return parse


positive_int = _number(int, 1, "a positive integer")
nonneg_int = _number(int, 0, "an integer >= 0")
positive_float = _number(float, 1e-300, "a positive number")
nonneg_float = _number(float, 0.0, "a number >= 0")
