"""The `afnc` console script: argparse subcommands, each a thin module in this package.

Each subcommand module defines ``add_parser(subparsers)`` (which registers the subcommand and sets
``func`` on its parser to a callable ``func(args) -> int``). Add a new one to ``_SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# module names (in this package) of the subcommands, in the order `afnc --help` lists them
_SUBCOMMANDS: list[str] = [
    "demo", "reproduce", "compare", "train_inverse", "evaluate", "fit", "tasks", "tune", "inspect",
]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="afnc",
        description="G-FNN online identification and adaptive fuzzy neural control (AFNC).",
    )
    parser.add_argument("--version", action="version", version=f"afnc-torch {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMANDS:
        importlib.import_module(f".{name}", __name__).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, FileNotFoundError, KeyError) as exc:
        print(f"afnc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
