"""The ``hjgym`` command (`hjgym.cli.main`), one module per command. Argparse lives here and in
the two report generators that still have their own ``__main__`` (``python -m hjgym.boards.training``,
``python -m hjgym.boards.rocket``)."""

from hjgym.cli.main import COMMANDS, build_parser, main

__all__ = ["COMMANDS", "build_parser", "main"]
