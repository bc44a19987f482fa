"""The package's layers (pyproject.toml's [tool.importlinter] contracts): no import from a lower
layer to a higher one, in-function imports included; no import cycle among siblings; the core
never imports gymnasium or torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hjgym

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    # in a subprocess: import-linter's console takes over and closes this process's stdout
    done = subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports; "
                           "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True, no_logo=True))"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 broken" in done.stdout and "3 kept" in done.stdout, done.stdout


def test_one_registry_of_problems_read_by_every_consumer():
    """`hjgym.problems.KIND` names every problem once; each builds a problem of its kind and name,
    and the commands offer exactly the registry's names of the kind they take."""
    from hjgym.cli import build_parser
    from hjgym.problems import KIND, PROBLEMS, ReachProblem, get_problem, problem_names
    from hjgym.reach.neural import NeuralProblem

    assert set(PROBLEMS) == set(KIND) and problem_names() == sorted(KIND)
    for name, kind in KIND.items():
        problem = get_problem(name, kind)
        assert problem.name == name and isinstance(problem, {"grid": ReachProblem, "neural": NeuralProblem}[kind])
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    for command, kind in (("solve", "grid"), ("train-value", "neural")):
        problem_arg = next(a for a in sub[command]._actions if a.dest == "problem")
        assert list(problem_arg.choices) == problem_names(kind), command
    with pytest.raises(ValueError, match=r"unknown grid problem 'rocket'; expected one of \['blimp'"):
        get_problem("rocket", "grid")
    with pytest.raises(ValueError, match="apply to grid problems only"):
        hjgym.value_function("rocket", grid_shape=(11, 11, 11))


def test_the_rocket_env_flies_the_registry_rocket_to_the_layout_pad():
    """One object per physical thing: the env's dynamics and pad are the rocket problem's, whose
    pad is the layout's (the figures draw the same layout)."""
    import gymnasium as gym
    import jax.numpy as jnp
    import numpy as np

    from hjgym import _files
    from hjgym.problems import ROCKET_LAYOUT, get_problem

    core = gym.make("hjgym/RocketLanding-v0").unwrapped.core
    problem = get_problem("rocket")
    assert _files.describe_pytree(core.dynamics) == _files.describe_pytree(problem.dynamics)
    assert _files.describe_pytree(core.target_function) == _files.describe_pytree(ROCKET_LAYOUT.pad_target())
    corner = jnp.array([ROCKET_LAYOUT.pad_half_width, ROCKET_LAYOUT.pad_height, 0, 0, 0, 0], jnp.float32)
    np.testing.assert_allclose(float(problem.target(corner)), 0.0, atol=1e-5)


def test_every_env_alias_resolves_through_one_table():
    from hjgym.baselines.training import resolve_env_id as training_resolve
    from hjgym.envs import ENV_ALIASES, resolve_env_id

    for short, env_id in ENV_ALIASES.items():
        assert resolve_env_id(short) == training_resolve(short) == env_id


class _PredictOnly:
    """A model with SB3's predict and no __call__ (what an import path may name)."""

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.array([0.25 if deterministic else -0.25], np.float32), state


PREDICT_ONLY = _PredictOnly()


def test_one_controller_adapter_for_the_harness_the_episode_runner_and_the_baselines():
    """`hjgym.controllers` is the protocol everywhere: the baselines re-export it, the harness's
    nominal specs build its adapters (a predict-only model: `SB3Controller`, deterministic; "zero":
    `ZeroController`), and the episode runner resets through its `reset_controller`."""
    import gymnasium as gym

    from hjgym import baselines, controllers
    from hjgym.harness import NominalSpec, SpecError
    from hjgym.metrics import episode

    for name in ("Controller", "SB3Controller", "ZeroController", "RandomController", "as_controller",
                 "reset_controller"):
        assert getattr(baselines, name) is getattr(controllers, name)
    assert episode.reset_controller is controllers.reset_controller
    env = gym.make("hjgym/DubinsClutter-v0")
    built = NominalSpec.make(f"{__name__}:PREDICT_ONLY").build(env)
    assert isinstance(built, controllers.SB3Controller) and built.model is PREDICT_ONLY
    np.testing.assert_array_equal(built(np.zeros(3, np.float32)), [0.25])  # deterministic actions
    assert isinstance(NominalSpec.make("zero").build(env), controllers.ZeroController)
    with pytest.raises(SpecError, match="is not a controller"):
        NominalSpec.make(f"{__name__}:ROOT").build(env)
