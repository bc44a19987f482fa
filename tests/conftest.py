"""Fixtures shared by the environment tests (test_envs.py, test_envs_episodes.py, test_envs_vector.py).

The small grid value functions are session-scoped: each is solved once per test session, into a
folder of the session's temporary directory (never the user's cache), and the same object -- with
its compiled functions -- serves every test file that asks for it. A test module that defines a
fixture of the same name (test_neural.py's ``dubins_vf``, for one) uses its own.
"""

from __future__ import annotations

import pytest

import hjgym

#: grid shapes of the small value functions (coarse, but with the paper problems' obstacles)
SMALL_DUBINS_GRID = (21, 51, 31)
SMALL_BLIMP_GRID = (21, 21, 11, 9)


@pytest.fixture(scope="session")
def envs_cache(tmp_path_factory):
    """The value-function cache folder of the environment tests (a session temporary folder)."""
    return tmp_path_factory.mktemp("hjgym-envs-cache")


@pytest.fixture(scope="session")
def dubins_vf(envs_cache):
    """The Dubins clutter safety value function on a 21 x 51 x 31 grid, clamped outside its domain."""
    return hjgym.value_function("dubins", grid_shape=SMALL_DUBINS_GRID, progress=False, directory=envs_cache,
                                out_of_domain="clamp")


@pytest.fixture(scope="session")
def blimp_vf(envs_cache):
    """The blimp safety value function on a 21 x 21 x 11 x 9 grid, clamped outside its domain."""
    return hjgym.value_function("blimp", grid_shape=SMALL_BLIMP_GRID, progress=False, directory=envs_cache,
                                out_of_domain="clamp")
