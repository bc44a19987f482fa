"""Value functions: the grid level-set solver and the ValueFunction interface."""

from hjgym._files import ValueFunctionFileError
from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.io import load, save
from hjgym.reach.grid.solver import ACCURACY, Convergence, SolverSettings, solve
from hjgym.reach.grid.value_function import GridValueFunction
from hjgym.reach.value_function import ValueFunction

__all__ = ["ACCURACY", "Convergence", "Grid", "GridValueFunction", "NeuralValueFunction", "SolverSettings",
           "ValueFunction", "ValueFunctionFileError", "load", "neural", "save", "solve"]


def __getattr__(name: str):
    # the neural part (optax, the training code) loads only when used
    if name == "neural":
        import importlib

        return importlib.import_module("hjgym.reach.neural")
    if name == "NeuralValueFunction":
        from hjgym.reach.neural.value_function import NeuralValueFunction

        return NeuralValueFunction
    raise AttributeError(f"module 'hjgym.reach' has no attribute {name!r}")
