"""Helpers shared by CLI verbs: progress bars, results and tables (only the CLI prints).

Conventions every verb follows: progress goes to stderr, so stdout holds only results; ``-q``
silences progress, warnings and the human-readable summary (errors still print); ``--json``
prints the verb's result as one JSON document on stdout instead of the summary.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager

QUIET = False
"""Set by ``simdex -q``: no progress, no summary tables."""


def stderr_console():
    from rich.console import Console

    return Console(stderr=True)


@contextmanager
def progress_bar(description: str) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar on stderr (nothing with ``-q``); yields ``update(done, total)``."""
    if QUIET:
        yield lambda done, total: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), transient=False, console=stderr_console()) as prog:
        task = prog.add_task(description, total=None)

        def update(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        yield update


def add_json(p, what: str = "the result") -> None:
    """``--json``: print ``what`` as JSON on stdout instead of the summary."""
    p.add_argument("--json", action="store_true",
                   help=f"print {what} as one JSON document on stdout (no summary)")


def emit(args, data, human: Callable[[], None]) -> None:
    """The verb's result: JSON with ``--json``, else ``human()`` unless ``-q``."""
    if getattr(args, "json", False):
        print(json.dumps(data, indent=2, sort_keys=True, default=str))
    elif not QUIET:
        human()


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


def _number(kind, minimum, name, below=None):
    """An argparse type: ``kind`` (int or float), finite, at least ``minimum`` (and less than
    ``below``, if given); the message names the value, so ``--budget -1`` is refused before any
    work."""
    import argparse
    import math

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {name}") from None
        if (kind is float and not math.isfinite(v)) or v < minimum or (
                below is not None and v >= below):
            raise argparse.ArgumentTypeError(f"{text} is not {name}")
        return v

    parse.__name__ = name  # argparse names the type in its messages
    return parse


positive_int = _number(int, 1, "a positive integer")
nonneg_int = _number(int, 0, "an integer >= 0")
positive_float = _number(float, 1e-300, "a positive number")
nonneg_float = _number(float, 0.0, "a number >= 0")
decay = _number(float, 0.0, "a decay in [0, 1)", below=1.0)
fraction = _number(float, 0.0, "a fraction in [0, 1)", below=1.0)


def playback_arg(text: str):
    """``auto`` or a rate >= 1 (an argparse type)."""
    import argparse

    if text.strip() == "auto":
        return "auto"
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto' or a number") from None
    if not rate >= 1 or rate == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: the rate must be a number >= 1")
    return rate
