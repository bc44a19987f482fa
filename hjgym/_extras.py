"""hjgym's optional extras, written once: which modules each needs and the line that installs it.

Everything that needs an extra calls `require` before it starts work, so a missing package stops a
command at once with the exact install line instead of a traceback minutes in.
"""

from __future__ import annotations

import importlib.util

__all__ = ["EXTRAS", "MissingExtra", "install_line", "require"]

#: extra -> (the modules it provides, what it is for)
EXTRAS = {
    "rl": (("stable_baselines3", "torch"), "stable-baselines3 agents (training, shipped agents, agent nominals)"),
    "plot": (("matplotlib",), "figures and rendering"),
    "ray": (("ray",), "the ray backend of sweeps"),
    "parquet": (("pyarrow",), "parquet results files"),
    "site": (("markdown",), "the boards' web pages (hjgym leaderboard --html)"),
}

# torch from PyPI is a CUDA build of several GB; the CPU wheel comes from PyTorch's own index
_CPU_TORCH = "pip install torch --index-url https://download.pytorch.org/whl/cpu"


_find_spec = importlib.util.find_spec  # a module attribute: the tests replace it to hide a package


class MissingExtra(ImportError):
    """An optional extra is not installed; the message says how to install it."""


def _entry(extra: str) -> tuple[tuple[str, ...], str]:
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; expected one of {sorted(EXTRAS)}")
    return EXTRAS[extra]


def install_line(extra: str) -> str:
    """The shell line that installs ``extra`` (for ``rl``: CPU torch first, then the extra)."""
    _entry(extra)
    line = f"pip install 'hjgym[{extra}]'"
    return f"{_CPU_TORCH} && {line}" if extra == "rl" else line


def require(extra: str, what: str | None = None) -> None:
    """Raise `MissingExtra` naming ``what`` needs it and the install line, unless every module of
    ``extra`` can be imported (found without importing it: checking costs nothing)."""
    modules, purpose = _entry(extra)
    missing = [m for m in modules if _find_spec(m) is None]
    if missing:
        raise MissingExtra(f"{what or purpose} needs the '{extra}' extra ({', '.join(missing)} not installed): "
                           f"{install_line(extra)}")
