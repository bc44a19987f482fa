"""The ``hjgym`` command (`hjgym.cli.main`), one module per command: the only place argparse lives
in the library."""

from hjgym.cli.main import COMMANDS, build_parser, main

__all__ = ["COMMANDS", "build_parser", "main"]
