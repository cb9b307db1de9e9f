"""The `afnc` console script: argparse subcommands, each a thin module in this package.

Each subcommand module defines ``add_parser(subparsers)`` (which registers the subcommand and sets
``func`` on its parser to a callable ``func(args) -> int``). Add a new one to ``_SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# module names (in this package) of the subcommands, in the order `afnc --help` lists them
_SUBCOMMANDS: list[str] = [
    "demo", "reproduce", "compare", "train_inverse", "evaluate", "fit", "tasks", "tune", "inspect", "robots",
]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommands' parsers by name (``afnc NAME``)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def build_parser() -> argparse.ArgumentParser:
    from .._version import __version__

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
    """Run ``afnc ARGV``; the exit status (0 done, 1 a non-finite result, 2 refused, 130 interrupted).

    An argument a subcommand does not know is reported with that subcommand's usage (exit 2); a refused
    setting or file is one line ``afnc CMD: error: ...``; Ctrl-C is one line ``afnc CMD: interrupted``
    (a run directory being written is removed first, ``_common.removing_on_failure``).
    """
    # The CLI never renders: with MuJoCo installed, pytorch-kinematics' import loads MuJoCo's GL backend,
    # whose glfw probe runs a Python subprocess that a Ctrl-C (or a worker's end) turns into a traceback
    # of its own on the terminal. A value the user set is kept.
    os.environ.setdefault("MUJOCO_GL", "disable")
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # argparse would report them with the top-level usage: report them as the subcommand's
        sub = _subparsers(parser).get(getattr(args, "command", None) or "")
        (sub or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, FileNotFoundError, KeyError) as exc:
        print(f"afnc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"afnc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
