"""Upwind first-derivative schemes against hj_reachability's, and their order of accuracy."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from hjgym.reach.grid import schemes
from hjgym.reach.grid.solver import SolverSettings

hj = pytest.importorskip("hj_reachability")
from hj_reachability import boundary_conditions  # noqa: E402
from hj_reachability.finite_differences import upwind_first  # noqa: E402

REFERENCE = {
    "first_order": upwind_first.first_order,
    "eno2": upwind_first.ENO2,
    "weno3": upwind_first.WENO3,
    "weno5": upwind_first.WENO5,
}


def periodic_shift(phi):
    """shift(k) -> phi_{i+k} for every node i of a periodic 1D array."""
    return lambda k: jnp.roll(phi, -k)


def ours(name, phi, dx):
    left, right = schemes.get_scheme(name)(periodic_shift(jnp.asarray(phi)), 1.0 / dx)
    return np.asarray(left, np.float64), np.asarray(right, np.float64)


def reference(name, phi, dx):
    left, right = REFERENCE[name](jnp.asarray(phi), dx, boundary_conditions.periodic)
    return np.asarray(left, np.float64), np.asarray(right, np.float64)


def datasets():
    rng = np.random.default_rng(0)
    n = 64
    dx = 2 * np.pi / n
    x = np.arange(n) * dx
    yield "random", rng.random(n), dx
    yield "random_steep", 5 * rng.standard_normal(n), 0.05
    yield "smooth", np.sin(x) + 0.3 * np.cos(3 * x + 0.5), dx
    yield "kink", np.abs(np.sin(x)) - 0.5, dx  # derivative jumps
    yield "step", np.where(x < np.pi, 1.0, -1.0), dx
    yield "constant_plus_noise", 1.0 + 1e-4 * rng.standard_normal(n), dx  # below the WENO epsilon


@pytest.mark.slow  # 12 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("name", sorted(REFERENCE))
@pytest.mark.parametrize(("label", "phi", "dx"), list(datasets()), ids=[d[0] for d in datasets()])
def test_matches_hj_reachability(name, label, phi, dx):
    phi = phi.astype(np.float32)
    left, right = ours(name, phi, dx)
    ref_left, ref_right = reference(name, phi, dx)
    # relative to the derivatives, plus float32 rounding of the data differenced over dx
    tol = 1e-5 * max(np.max(np.abs(ref_left)), np.max(np.abs(ref_right))) + 1e-6 * np.max(np.abs(phi)) / dx
    assert np.max(np.abs(left - ref_left)) <= tol
    assert np.max(np.abs(right - ref_right)) <= tol


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_exact_for_linear_data_and_upwind_sides(name):
    """Linear data: both sides give the slope. A kink |x|: the left side sees -1, the right +1."""
    n = 32
    x = np.arange(n, dtype=np.float32) * 0.1
    left, right = schemes.get_scheme(name)(lambda k: jnp.asarray(3.0 * (x[4 + k : n - 4 + k])), 10.0)
    np.testing.assert_allclose(np.asarray(left), 3.0, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(right), 3.0, rtol=1e-4)
    v = np.abs(np.arange(-6, 7, dtype=np.float32))  # kink at index 6
    left, right = schemes.get_scheme(name)(lambda k: jnp.asarray(v[6 + k : 7 + k]), 1.0)
    assert float(left[0]) == pytest.approx(-1.0, abs=1e-5)
    assert float(right[0]) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("name", sorted(REFERENCE))
@pytest.mark.parametrize("scale", [1e3, 1e5, 1e8])
def test_steep_data_stays_finite_and_bounded(name, scale):
    """Large gradient jumps (a steep target function) must not overflow the WENO weights: the result
    stays a combination of the one-sided differences, bounded by a few times the largest."""
    rng = np.random.default_rng(1)
    n, dx = 64, 0.01
    x = np.arange(n) * dx
    for phi in (scale * np.abs(x - x.mean()), scale * dx * rng.standard_normal(n)):
        phi = phi.astype(np.float32)
        left, right = ours(name, phi, dx)
        assert np.all(np.isfinite(left)) and np.all(np.isfinite(right))
        bound = 3.5 * np.abs(np.diff(np.concatenate([phi, phi[:1]]))).max() / dx
        assert np.abs(left).max() <= bound and np.abs(right).max() <= bound


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_weno5_is_fifth_order_on_smooth_data():
    errors = []
    for n in (16, 32, 64):
        dx = 2 * np.pi / n
        x = np.arange(n) * dx
        phi = np.sin(x + 0.3).astype(np.float32)
        exact = np.cos(x + 0.3)
        left, right = ours("weno5", phi, dx)
        errors.append(max(np.abs(left - exact).max(), np.abs(right - exact).max()))
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(rates > 4.0), (errors, rates)
    assert errors[-1] < 1e-5


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize(("name", "order"), [("first_order", 1), ("eno2", 2), ("weno3", 2)])
def test_lower_order_schemes_converge(name, order):
    errors = []
    for n in (32, 64, 128):
        dx = 2 * np.pi / n
        x = np.arange(n) * dx
        left, _ = ours(name, np.sin(x + 0.3).astype(np.float32), dx)
        errors.append(np.abs(left - np.cos(x + 0.3)).max())
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(rates > order - 0.4), (errors, rates)


def test_ghost_widths():
    assert {name: schemes.ghost_width(name) for name in schemes.SCHEMES} == {
        "first_order": 1, "eno2": 2, "weno3": 2, "weno5": 3}


@pytest.mark.parametrize("call", [schemes.get_scheme, schemes.ghost_width, lambda n: SolverSettings(scheme=n)],
                         ids=["get_scheme", "ghost_width", "SolverSettings"])
def test_unknown_scheme_lists_valid_names(call):
    with pytest.raises(ValueError, match=r"'weno7'.*eno2.*first_order.*weno3.*weno5"):
        call("weno7")
