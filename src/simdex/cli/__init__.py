"""The ``simdex`` command line: a thin layer over the Python API.

Each verb lives in its own module with a ``register(subparsers)`` function, so ``simdex --help``
imports nothing heavy (torch, faiss, cv2 are imported inside the commands).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from simdex.errors import SimdexError

# Modules under simdex.cli that add verbs, in help order.
VERB_MODULES = ("demo", "pool", "synth", "robot", "mine", "curate", "train", "flywheel", "export",
                "report", "view", "verify", "bench")


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (the verb, the problem, where to look), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _global_options(p: argparse.ArgumentParser, top: bool) -> None:
    """-v and -q, accepted before or after any verb (a verb's copy does not reset the top's)."""
    default = False if top else argparse.SUPPRESS
    p.add_argument("-v", "--verbose", action="store_true", default=default,
                   help="log at INFO level; tracebacks with errors")
    p.add_argument("-q", "--quiet", action="store_true", default=default,
                   help="only errors: no progress, warnings or summary")


def _subparsers(p: argparse.ArgumentParser):
    for action in p._actions:  # argparse keeps sub-commands here
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):
                yield child
                yield from _subparsers(child)


def build_parser() -> argparse.ArgumentParser:
    from simdex import __version__

    parser = _Parser(
        prog="simdex",
        description="Mine egocentric human data that resembles robot demonstrations (SiMDex).",
    )
    _global_options(parser, top=True)
    parser.add_argument("--version", action="version", version=f"simdex {__version__}",
                        help="print the version and exit")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for name in VERB_MODULES:
        try:
            mod = importlib.import_module(f"simdex.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"simdex.cli.{name}":
                continue  # verb not shipped yet
            raise
        mod.register(sub)
    for child in _subparsers(parser):
        _global_options(child, top=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one verb. Every failure is one line on stderr (the file, the reason, what happened)
    and exit code 2; ``-v`` adds the traceback. An unexpected internal error exits with 1."""
    import errno

    from simdex.cli import common

    parser = build_parser()
    args = parser.parse_args(argv)
    common.QUIET = bool(args.quiet)
    level = logging.INFO if args.verbose else logging.ERROR if args.quiet else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except SimdexError as e:
        _fail(args, f"simdex: error: {e}")
        return 2
    except OSError as e:
        from simdex.io import is_disk_full

        where = e.filename or "simdex"
        if e.errno in (errno.ENOSPC, errno.EDQUOT) or is_disk_full(e):  # numpy: no errno
            _fail(args, f"simdex: error: {where}: disk full or file-size limit reached "
                        f"({e.strerror or e}) (stopped; free space and run the same command "
                        "again to resume)")
        else:
            _fail(args, f"simdex: error: {where}: {e.strerror or e} (stopped)")
        return 2
    except KeyboardInterrupt:
        print(f"simdex: interrupted; {INTERRUPTED[getattr(args, 'interrupt', 'resume')]}",
              file=sys.stderr)
        return 130
    except MemoryError:
        _fail(args, "simdex: error: out of memory (stopped; try fewer --workers or a smaller "
                    "--batch)")
        return 2
    except Exception as e:  # a bug: still one line, the traceback with -v
        _fail(args, f"simdex: internal error: {type(e).__name__}: {e} (run with -v for the "
                    "traceback, and please report it)")
        return 1


INTERRUPTED = {
    "resume": "finished work is kept: run the same command again to resume",
    "atomic": "nothing was written or replaced (the output is built beside --out and moved in "
              "only when complete); run the same command again to start over",
    "none": "nothing was written",
    "rerun": "what was written may be incomplete; run the same command again to redo it",
}
"""What an interrupt leaves, per verb (``set_defaults(interrupt=...)``; default "resume")."""


def _fail(args, line: str) -> None:
    if getattr(args, "verbose", False):
        import traceback

        traceback.print_exc(file=sys.stderr)
    print(line, file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
