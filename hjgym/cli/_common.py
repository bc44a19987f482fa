"""What the commands share: the help formatter, the grid-shape option, the error line, the executor options."""

from __future__ import annotations

import argparse
import sys

__all__ = ["HelpFormatter", "executor_args", "fail", "grid_shape"]


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, where it has one the help does not already state."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if (default not in (None, False, argparse.SUPPRESS) and not isinstance(action, argparse._HelpAction)
                and "default" not in text and action.option_strings):
            text += " (default: %(default)s)"
        return text


def grid_shape(text: str, ndim: int | None = None) -> tuple[int, ...]:
    """A grid shape ``101,281,181`` (or ``101x281x181``): integers >= 3, ``ndim`` of them when given."""
    try:
        shape = tuple(int(s) for s in text.lower().replace("x", ",").split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid must be integers like 101,281,181; got {text!r}") from None
    if not shape or any(s < 3 for s in shape):
        raise argparse.ArgumentTypeError(f"grid needs >= 3 nodes per dimension; got {text!r}")
    if ndim is not None and len(shape) != ndim:
        raise argparse.ArgumentTypeError(f"grid needs {ndim} sizes; got {text!r}")
    return shape


def fail(command: str, exc: Exception) -> int:
    """Print ``hjgym COMMAND: message`` to stderr; the exit status 2."""
    print(f"hjgym {command}: {exc}", file=sys.stderr)
    return 2


def executor_args(p) -> None:
    p.add_argument("--workers", type=int, default=1, help="local worker processes (1: in this process); with "
                                                            "--backend ray, the CPUs of a local Ray instance")
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="where the episodes run")
    p.add_argument("--address", default=None, help="a Ray cluster's address (ray://host:port or auto)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
