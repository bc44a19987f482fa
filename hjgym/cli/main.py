"""The ``hjgym`` command line: one module per command, each with ``add_parser(sub)`` and ``run(args)``.

Parsing loads argparse only; a command's libraries (JAX, torch, matplotlib) load when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from hjgym.cli._common import HelpFormatter

__all__ = ["COMMANDS", "build_parser", "main"]

_DESCRIPTION = ("hjgym: Hamilton-Jacobi reachability safety and liveness filters for Gymnasium environments. "
                "Each command's --help gives its options.")

#: the commands, in the order ``hjgym --help`` lists them: each a module of this package
COMMANDS = ("solve", "train", "evaluate", "leaderboard", "demo", "train_value", "train_board", "verify_rocket")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hjgym", description=_DESCRIPTION, formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"hjgym.cli.{name}").add_parser(sub)
    for command in sub.choices.values():
        command.formatter_class = HelpFormatter
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
