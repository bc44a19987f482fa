"""examples/air3d_env.py: a new environment in one file plus one registry entry, filtered by the
unchanged library (issue 16's worked example)."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
GRID = (31, 31, 31)


@pytest.fixture(scope="module")
def air3d():
    import sys

    sys.path.insert(0, str(EXAMPLES))
    try:
        import air3d_env
    finally:
        sys.path.remove(str(EXAMPLES))
    return air3d_env


def _pursue(obs):
    """The evader turns towards the pursuer: the nominal that tries hardest to be caught."""
    return np.sign(np.arctan2(obs[:, 1], obs[:, 0]))[:, None].astype(np.float32)


def _episodes(air3d, filter_name, n=192, steps=60):
    """One 3 s episode per row under the adversarial pursuer: captured per row, V at the start,
    and the filter's level (0 without one)."""
    from hjgym.wrappers import VectorSafetyFilterWrapper

    venv = gym.make_vec("example/Air3D-v0", num_envs=n, vectorization_mode="vector_entry_point",
                        disturbance="adversarial", value_grid=GRID, horizon=steps * 0.05)
    env = VectorSafetyFilterWrapper(venv, filter_name, report_time=False) if filter_name else venv
    obs, _ = env.reset(seed=0)
    vf = venv.unwrapped.core.value_function()
    v0 = np.asarray(vf.value(venv.unwrapped.core.model_states()))
    captured, over = np.zeros(n, bool), np.zeros(n, bool)
    level = 0.0
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(_pursue(obs))
        captured |= ~over & np.asarray(info["collision"], bool)
        over |= term | trunc
        if filter_name:
            level = info["safety_filter"]["level"] or 0.0
    venv.close()
    return captured, v0, level


@pytest.mark.slow  # a 31^3 solve, its safe level and 2 x 192 episodes: 35 s on 2 cores
def test_the_example_env_is_filtered_by_the_library_as_it_is(air3d):
    """From every start outside the BRT (at the filter's sampled-data level), LR keeps the evader
    uncaught by the worst-case pursuer; without a filter the same nominal is caught."""
    caught_free, v0_free, _ = _episodes(air3d, None)
    caught, v0, level = _episodes(air3d, "lr")
    assert np.array_equal(v0_free, v0) and level > 0  # the same starts (seed 0); a sampled-data level
    safe = v0 > level
    assert safe.sum() >= 40, safe.sum()  # enough starts outside the BRT to mean something
    assert caught_free[safe].mean() > 0.3, caught_free[safe].mean()  # the nominal does try to get caught
    assert not caught[safe].any(), np.flatnonzero(caught & safe)


def test_the_example_env_is_a_gymnasium_env(air3d):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("example/Air3D-v0", value_grid=GRID)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (3,) and 8.0 <= obs[0] <= 18.0 and -math.pi <= obs[2] < math.pi
    with pytest.raises(ValueError, match="disturbance must be"):
        gym.make("example/Air3D-v0", disturbance="gusty")
