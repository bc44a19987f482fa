"""The problem modes, written once for every layer (the dynamics' Hamiltonian signs, the solvers,
the filters and the episode metrics read them from here).

* ``"safety"``: avoid {l <= 0}; the control maximises V.
* ``"liveness"``: reach {l <= 0}; the control minimises V.
* ``"reach_avoid"``: reach {l <= 0} while staying out of an obstacle {o <= 0}; the control
  minimises V, as in liveness (`hjgym.reach.grid.solver`).
"""

from __future__ import annotations

MODES = ("safety", "liveness", "reach_avoid")


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
    return mode


def mode_sign(mode: str) -> int:
    """+1 for safety (the control maximises), -1 for liveness and reach-avoid (it minimises: reach
    the target; in reach-avoid, while staying out of an obstacle)."""
    return 1 if check_mode(mode) == "safety" else -1
