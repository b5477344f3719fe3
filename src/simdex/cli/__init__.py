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
VERB_MODULES = ("demo", "pool", "synth", "robot", "mine", "train", "export", "report", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except SimdexError as e:
        print(f"simdex: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("simdex: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
