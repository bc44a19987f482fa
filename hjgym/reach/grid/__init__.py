"""The grid level-set solver."""

from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.solver import ACCURACY, Convergence, SolverSettings, solve

__all__ = ["ACCURACY", "Convergence", "Grid", "SolverSettings", "solve"]
