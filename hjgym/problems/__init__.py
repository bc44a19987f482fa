"""The named problems, grid and neural alike, and their value functions.

* `hjgym.problems.layouts` -- the geometry of every arena, once.
* `hjgym.problems.grid` -- `ReachProblem` and the paper's grid problems, solved once into the
  cache folder (`cache_dir`) and loaded after.
* `hjgym.problems.neural` -- the neural problems (the paper's rocket) and the runs that train them.
* `hjgym.problems.shipped` -- the trained networks shipped in the package.

`KIND` is the one registry of names: each problem is built by the function of its name in
``hjgym.problems.<kind>``. `value_function(name)` gives a grid problem's solved value function or
a neural one's shipped network. Importing this package loads neither JAX nor the solvers (the
``hjgym`` command's --help reads the names); building a problem does.
"""

from __future__ import annotations

import importlib
import os

__all__ = ["BLIMP_LAYOUT", "BLIMP_WALL_MARGIN", "DUBINS_LAYOUT", "DUBINS_PHYSICS_MISMATCH", "KIND", "KINDS",
           "MOVING_DISKS_LAYOUT", "PROBLEMS", "ROCKET_LAYOUT", "WOBBLING_DISKS_LAYOUT", "BlimpLayout", "DubinsLayout",
           "MovingDisksLayout", "ReachProblem", "RocketLayout", "cache_dir", "cache_path", "get_problem",
           "load_or_solve", "problem_names", "value_function"]

#: the kinds of problem: "grid" (solved on a grid, `ReachProblem`) and "neural" (learned,
#: `hjgym.reach.neural.NeuralProblem`), each a module of this package
KINDS = ("grid", "neural")
#: every named problem and its kind
KIND = {"dubins": "grid", "dubins_physics": "grid", "dubins_moving": "grid", "dubins_moving_wobble": "grid",
        "blimp": "grid", "blimp_walls": "grid", "rocket": "neural", "dubins_disk": "neural"}


def _builder(kind: str, name: str):
    def build():
        return getattr(importlib.import_module(f"hjgym.problems.{kind}"), name)()

    build.__name__ = build.__qualname__ = name
    build.__doc__ = f"Build the {kind} problem {name!r} (hjgym.problems.{kind}.{name})."
    return build


#: every named problem: name -> a function that builds it
PROBLEMS = {name: _builder(kind, name) for name, kind in KIND.items()}

#: names this package re-exports from its modules, loaded on first use
_EXPORTS = {"BLIMP_LAYOUT": "layouts", "DUBINS_LAYOUT": "layouts", "MOVING_DISKS_LAYOUT": "layouts",
            "ROCKET_LAYOUT": "layouts", "BlimpLayout": "layouts", "DubinsLayout": "layouts",
            "MovingDisksLayout": "layouts", "RocketLayout": "layouts", "WOBBLING_DISKS_LAYOUT": "layouts",
            "BLIMP_WALL_MARGIN": "grid", "DUBINS_PHYSICS_MISMATCH": "grid", "ReachProblem": "grid",
            "cache_dir": "grid", "cache_path": "grid", "load_or_solve": "grid"}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"hjgym.problems.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'hjgym.problems' has no attribute {name!r}")


def problem_names(kind: str | None = None) -> list[str]:
    """The problems' names, sorted; only those of ``kind`` ("grid" or "neural") when given."""
    if kind is not None and kind not in KINDS:
        raise ValueError(f"unknown problem kind {kind!r}; expected one of {list(KINDS)}")
    return sorted(n for n, k in KIND.items() if kind is None or k == kind)


def get_problem(name: str, kind: str | None = None):
    """The named problem (a `ReachProblem` or a `NeuralProblem`); with ``kind``, only one of that kind."""
    names = problem_names(kind)
    if name not in names:
        what = "problem" if kind is None else f"{kind} problem"
        raise ValueError(f"unknown {what} {name!r}; expected one of {names}")
    return PROBLEMS[name]()


def value_function(name_or_problem, *, grid_shape=None, accuracy: str | None = None, recompute: bool = False,
                   progress: bool = True, directory: str | os.PathLike | None = None, **options):
    """The value function of a named problem: a grid problem's loaded from the cache, or solved and
    cached; a neural problem's shipped network at its verified level (`hjgym.problems.shipped`).

    A cached file whose checksum or fingerprint does not match is reported (a warning) and
    recomputed, never used. ``options`` (``gradient_scheme``, ``out_of_domain``) go to the
    `GridValueFunction`; ``grid_shape`` and ``accuracy`` change a grid problem's grid and scheme.
    """
    if isinstance(name_or_problem, str) and KIND.get(name_or_problem) == "neural":
        given = {k: v for k, v in {"grid_shape": grid_shape, "accuracy": accuracy, **options}.items() if v is not None}
        if given or recompute:
            raise ValueError(f"{name_or_problem!r} is a neural problem with shipped weights: "
                             f"{sorted(given) + (['recompute'] if recompute else [])} apply to grid problems only")
        from hjgym.problems.shipped import shipped_value_function

        return shipped_value_function(name_or_problem)
    from hjgym.problems.grid import load_or_solve

    problem = get_problem(name_or_problem, "grid") if isinstance(name_or_problem, str) else name_or_problem
    if grid_shape is not None:
        problem = problem.with_grid(grid_shape)
    if accuracy is not None:
        problem = problem.with_accuracy(accuracy)
    return load_or_solve(problem, recompute=recompute, progress=progress, directory=directory, **options)[0]
