"""Entry point of the ``mpf6d`` command.

Each subcommand lives in its own module ``mpf6d.cli.<name>`` exposing ``register(subparsers)``, which
adds its parser and sets ``func`` to a callable taking the parsed arguments and returning an exit code.
A module that does not exist yet is simply absent from the command.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from mpf6d import __version__
from mpf6d.errors import Mpf6dError

SUBCOMMANDS = ("data", "synth", "train", "eval", "score", "predict", "track", "bench", "export")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mpf6d", description="MPF6D 6D pose estimation from RGB-D images.")
    parser.add_argument("--version", action="version", version=f"mpf6d {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"mpf6d.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"mpf6d.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except Mpf6dError as e:
        print(f"mpf6d {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mpf6d {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
