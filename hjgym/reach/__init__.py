"""Value functions: the grid level-set solver and the ValueFunction interface."""

from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.solver import ACCURACY, Convergence, SolverSettings, solve
from hjgym.reach.io import ValueFunctionFileError, load, save
from hjgym.reach.value_function import GridValueFunction, ValueFunction

__all__ = ["ACCURACY", "Convergence", "Grid", "GridValueFunction", "SolverSettings", "ValueFunction",
           "ValueFunctionFileError", "load", "save", "solve"]
