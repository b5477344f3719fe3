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
VERB_MODULES = ("demo", "pool", "synth", "robot", "mine", "train", "export", "report", "verify",
                "bench")


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (the verb, the problem, where to look), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="simdex",
        description="Mine egocentric human data that resembles robot demonstrations (SiMDex).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for name in VERB_MODULES:
        try:
            mod = importlib.import_module(f"simdex.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"simdex.cli.{name}":
                continue  # verb not shipped yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one verb. Every failure is one line on stderr (the file, the reason, what happened)
    and exit code 2; ``-v`` adds the traceback. An unexpected internal error exits with 1."""
    import errno

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except SimdexError as e:
        _fail(args, f"simdex: error: {e}")
        return 2
    except OSError as e:
        where = e.filename or "simdex"
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            _fail(args, f"simdex: error: {where}: disk full (stopped; free space and run the "
                        "same command again to resume)")
        else:
            _fail(args, f"simdex: error: {where}: {e.strerror or e} (stopped)")
        return 2
    except KeyboardInterrupt:
        print("simdex: interrupted; finished work is kept (run the same command again to go "
              "on where it can resume)", file=sys.stderr)
        return 130
    except MemoryError:
        _fail(args, "simdex: error: out of memory (stopped; try fewer --workers or a smaller "
                    "--batch)")
        return 2
    except Exception as e:  # a bug: still one line, the traceback with -v
        _fail(args, f"simdex: internal error: {type(e).__name__}: {e} (run with -v for the "
                    "traceback, and please report it)")
        return 1


def _fail(args, line: str) -> None:
    if getattr(args, "verbose", False):
        import traceback

        traceback.print_exc(file=sys.stderr)
    print(line, file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
