"""Fixtures shared by every test folder (the tests mirror the package: tests/reach/, tests/filters/,
tests/envs/, ...; the helpers _systems.py and _env_checks.py sit here, importable from any folder).

The small grid value functions are session-scoped: each is solved once per test session, into a
folder of the session's temporary directory (never the user's cache, shared by the pytest-xdist
workers), and the same object -- with its compiled functions -- serves every test file that asks
for it. Each fixture name means one fixture in the whole suite.

For every test session (not only the environment tests) it also turns on a JAX compilation cache
in a temporary folder (`pytest_configure`) and loads the Hypothesis profile ``ci`` (derandomized:
every run draws the same examples, so a property test cannot pass on one run and fail on the next;
``HYPOTHESIS_PROFILE=explore`` draws fresh random examples, for hunting new counterexamples).
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest
from hypothesis import settings

import hjgym

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

#: grid shapes of the small value functions (coarse, but with the paper problems' obstacles)
SMALL_DUBINS_GRID = (21, 51, 31)
SMALL_MOVING_GRID = (21, 41, 17)
SMALL_BLIMP_GRID = (21, 21, 11, 9)


_JAX_CACHE: list[str] = []


def pytest_configure(config):
    """A JAX compilation cache for the session (unless ``JAX_COMPILATION_CACHE_DIR`` names one, kept
    across runs, or ``HJGYM_TESTS_JAX_CACHE=0`` switches it off).

    Environments of one kind share their compilation within a process (hjgym/envs/compiled.py),
    but the tests also build many filters, solvers and networks of the same shapes in different
    objects: with the cache, a repeated compilation reuses the first one's XLA executable (its
    tracing still runs). The cache lives in a temporary folder removed at the end of the session,
    so no executable outlives the code that compiled it.
    """
    if os.environ.get("HJGYM_TESTS_JAX_CACHE") == "0":
        return
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") and not os.environ.get("HJGYM_TESTS_SHARED_JAX_CACHE"):
        # the user's own cache, kept across runs (the README's second fast-loop command): small
        # programs are cached too unless the user set the thresholds; the workers inherit them
        for name, kind, default in (("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", float, "0.05"),
                                    ("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", int, "0")):
            os.environ.setdefault(name, default)
            jax.config.update(name.lower(), kind(os.environ[name]))
        return

    # under pytest-xdist the workers start after the controller's configure and inherit its
    # environment: they share its folder, and only the controller removes it
    folder = os.environ.get("HJGYM_TESTS_SHARED_JAX_CACHE")
    if folder is None:
        folder = tempfile.mkdtemp(prefix="hjgym-tests-jax-cache-")
        os.environ["HJGYM_TESTS_SHARED_JAX_CACHE"] = folder
        _JAX_CACHE.append(folder)
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.05)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    # the processes the tests start (CLI commands, process pools, Ray workers) read JAX's
    # settings from the environment: they share the cache too
    os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.05"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"


def _short(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (tuple, list)) or type(value).__name__ == "ndarray":
        return "(" + ",".join(_short(v) for v in list(value)) + ")"
    if isinstance(value, dict):
        return ",".join(f"{k}={_short(v)}" for k, v in value.items()) or "defaults"
    return str(value)


def pytest_make_parametrize_id(config, val, argname):
    """Parametrize ids that say what was tested: ``gamma=4,step=0.05`` for a dict of arguments,
    ``(1,0.6,0)`` for a state, instead of ``kwargs0`` or ``x00``."""
    if isinstance(val, (dict, tuple, list)) or type(val).__name__ == "ndarray":
        text = _short(val)
        return text if len(text) <= 60 else None
    return None


def pytest_unconfigure(config):
    for folder in _JAX_CACHE:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="session")
def envs_cache(tmp_path_factory):
    """The value-function cache folder of the tests (a session temporary folder, shared by the
    pytest-xdist workers of a run: what one worker solved, the others load)."""
    base = tmp_path_factory.getbasetemp()
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "hjgym-envs-cache"
    folder.mkdir(exist_ok=True)
    return folder


@pytest.fixture(scope="session", autouse=True)
def session_cache_dir(envs_cache):
    """HJGYM_CACHE_DIR is the session's cache folder for every test (a test that needs a folder of
    its own sets its own): what any test solved -- a value function, a safe level -- every later
    one loads, whichever worker it runs on."""
    old = os.environ.get("HJGYM_CACHE_DIR")
    os.environ["HJGYM_CACHE_DIR"] = str(envs_cache)
    yield envs_cache
    if old is None:
        os.environ.pop("HJGYM_CACHE_DIR", None)
    else:
        os.environ["HJGYM_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def dubins_vf(envs_cache):
    """The Dubins clutter safety value function on a 21 x 51 x 31 grid, clamped outside its domain."""
    return hjgym.value_function("dubins", grid_shape=SMALL_DUBINS_GRID, progress=False, directory=envs_cache,
                                out_of_domain="clamp")


@pytest.fixture(scope="session")
def dubins_vf_medium(envs_cache):
    """The Dubins clutter value function on a 41 x 101 x 61 grid (5 cm, 6 degrees), clamped: fine
    enough for a safe level that leaves the car room (c = 0.04 at 0.05 s)."""
    return hjgym.value_function("dubins", grid_shape=(41, 101, 61), progress=False, directory=envs_cache,
                                out_of_domain="clamp")


@pytest.fixture(scope="session")
def dubins_physics_vf(envs_cache):
    """The physics twin's value function on the small 21 x 51 x 31 grid, clamped."""
    return hjgym.value_function("dubins_physics", grid_shape=SMALL_DUBINS_GRID, progress=False, directory=envs_cache,
                                out_of_domain="clamp")


@pytest.fixture(scope="session")
def dubins_moving_vf(envs_cache):
    """The reach-avoid V(x, t) of hjgym/DubinsMovingObstacles-v0 on a 21 x 41 x 17 grid, clamped."""
    return hjgym.value_function("dubins_moving", grid_shape=SMALL_MOVING_GRID, progress=False, directory=envs_cache,
                                out_of_domain="clamp")


@pytest.fixture(scope="session")
def blimp_vf(envs_cache):
    """The blimp safety value function on a 21 x 21 x 11 x 9 grid, clamped outside its domain."""
    return hjgym.value_function("blimp", grid_shape=SMALL_BLIMP_GRID, progress=False, directory=envs_cache,
                                out_of_domain="clamp")


@pytest.fixture(scope="session")
def blimp_walls_vf(envs_cache):
    """The walled blimp's (hjgym/BlimpWalls-v0) value function on the same small grid, clamped."""
    return hjgym.value_function("blimp_walls", grid_shape=SMALL_BLIMP_GRID, progress=False, directory=envs_cache,
                                out_of_domain="clamp")


_SKIPPED: list[str] = []


def pytest_runtest_logreport(report):
    if report.skipped:
        _SKIPPED.append(report.nodeid)


def pytest_sessionfinish(session, exitstatus):
    """With ``HJGYM_TESTS_FORBID_SKIPS=1`` (.ci/run sets it), a skipped test fails the run: CI
    installs every test dependency, so a skip there means a dependency or a device went missing."""
    if _SKIPPED and os.environ.get("HJGYM_TESTS_FORBID_SKIPS") == "1" and not hasattr(session.config, "workerinput"):
        print(f"\n{len(_SKIPPED)} tests skipped, which HJGYM_TESTS_FORBID_SKIPS=1 forbids: {_SKIPPED}")
        session.exitstatus = 1
