"""The ``hjgym`` command (`hjgym.cli.main`); the only place argparse lives, with the boards' own
report generators (``python -m hjgym.boards.training``, ``python -m hjgym.boards.rocket``)."""

from hjgym.cli.main import COMMANDS, build_parser, main

__all__ = ["COMMANDS", "build_parser", "main"]
