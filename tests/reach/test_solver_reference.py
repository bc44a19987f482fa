"""The grid solver against closed-form value functions (hj_reachability: test_solver_vs_hj_reachability.py).

Closed forms (tau = T - t is the time to go; the HJI-VI keeps the minimum of l along the way):

* simple motion x' = u, ||u|| <= 1, liveness, l = ||x|| - r: the controller heads for the origin,
  V = max(||x|| - tau, 0) - r.
* x' = u + d, ||u|| <= a < ||d|| <= b, safety, l = ||x|| - r: the disturbance closes at b - a,
  V = max(||x|| - (b - a) tau, 0) - r. (When a > b instead, V = l: the controller escapes.)
* double integrator x1' = x2, x2' = u, |u| <= 1, liveness, l = |x1| - r: full braking towards 0 is
  optimal, V = max(min(|x1|, |x1| + s x2 tau - tau^2 / 2), 0) - r with s = sign(x1).
"""

from __future__ import annotations

import numpy as np
import pytest
from _systems import DoubleIntegrator, SimpleMotion

from hjgym.reach import Grid, SolverSettings, solve
from hjgym.sets import Ball, Rectangle, Sphere

# radius 0.55: no node of the 0.1-spaced grids lies on the circle (no float32 ties in V <= 0)
DISK = Sphere((0.0, 0.0), 0.55, dims=(0, 1))


def simple_motion_liveness(n, horizon=0.5, r=0.5, settings=None):
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (n, n))
    vf = solve(SimpleMotion(), grid, Sphere((0.0, 0.0), r, dims=(0, 1)), horizon, "liveness", settings=settings,
               progress=False)
    rho = np.linalg.norm(grid.states(np.float64), axis=-1)
    exact = np.maximum(rho - horizon, 0.0) - r
    return grid, np.asarray(vf.values[0], np.float64), exact, rho


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_simple_motion_liveness_closed_form():
    horizon, r = 0.5, 0.5
    grid, v, exact, rho = simple_motion_liveness(81, horizon, r)
    smooth = (np.abs(rho - horizon) > 0.15) & (rho < 1.7)  # away from the kink, inside the domain
    assert np.abs(v - exact)[smooth].max() < 2e-3
    assert np.abs(v - exact)[rho < 1.7].max() < 0.05
    # the BRT is the disk of radius r + T
    brt = v <= 0
    assert np.all(brt[rho < r + horizon - 0.05])
    assert not np.any(brt[rho > r + horizon + 0.05])
    # the inside of the reachable disk: the controller gets to the centre, V = -r
    np.testing.assert_allclose(v[rho < horizon - 0.15], -r, atol=2e-3)


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_simple_motion_liveness_intermediate_times():
    """V(x, t) for several t, from one solve: the cone shrinks linearly with the time to go."""
    horizon, r = 0.6, 0.3
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (61, 61))
    vf = solve(SimpleMotion(), grid, Sphere((0.0, 0.0), r, dims=(0, 1)), horizon, "liveness", times=4,
               progress=False)
    rho = np.linalg.norm(grid.states(np.float64), axis=-1)
    np.testing.assert_allclose(np.asarray(vf.times), [0.0, 0.2, 0.4, 0.6], atol=1e-6)
    for k, t in enumerate(np.asarray(vf.times)):
        tau = horizon - t
        exact = np.maximum(rho - tau, 0.0) - r
        mask = (np.abs(rho - tau) > 0.15) & (rho < 1.7)
        assert np.abs(np.asarray(vf.values[k]) - exact)[mask].max() < 3e-3, t


@pytest.mark.parametrize(("a", "b"), [(0.5, 1.0), (0.25, 1.0)])
def test_disturbance_dominates_safety_closed_form(a, b):
    horizon, r = 0.6, 0.4
    dyn = SimpleMotion(control_set=Ball.centered(2, a), disturbance_set=Ball.centered(2, b))
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (81, 81))
    vf = solve(dyn, grid, Sphere((0.0, 0.0), r, dims=(0, 1)), horizon, "safety", progress=False)
    rho = np.linalg.norm(grid.states(np.float64), axis=-1)
    reach = (b - a) * horizon
    exact = np.maximum(rho - reach, 0.0) - r
    v = np.asarray(vf.values[0])
    smooth = (np.abs(rho - reach) > 0.15) & (rho < 1.7)
    assert np.abs(v - exact)[smooth].max() < 3e-3
    brt = v <= 0
    assert np.all(brt[rho < r + reach - 0.05])
    assert not np.any(brt[rho > r + reach + 0.05])


def test_control_dominates_safety_keeps_the_obstacle():
    dyn = SimpleMotion(control_set=Ball.centered(2, 1.0), disturbance_set=Ball.centered(2, 0.5))
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (41, 41))
    vf = solve(dyn, grid, DISK, 1.0, "safety", progress=False)
    rho = np.linalg.norm(grid.states(np.float64), axis=-1)
    v = np.asarray(vf.values[0])
    np.testing.assert_allclose(v[rho < 1.8], (rho - 0.55)[rho < 1.8], atol=1e-5)
    assert np.array_equal(v <= 0, rho - 0.55 <= 0)


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_double_integrator_liveness_closed_form():
    horizon, r = 0.5, 0.2
    grid = Grid((-2.0, -2.5), (2.0, 2.5), (81, 101))
    target = Rectangle((-r,), (r,), dims=(0,), exact=False)  # |x1| - r
    vf = solve(DoubleIntegrator(), grid, target, horizon, "liveness", progress=False)
    x = grid.states(np.float64)
    x1, x2 = x[..., 0], x[..., 1]
    s = np.where(x1 >= 0, 1.0, -1.0)
    braking = np.abs(x1) + s * x2 * horizon - horizon**2 / 2
    exact = np.maximum(np.minimum(np.abs(x1), braking), 0.0) - r
    v = np.asarray(vf.values[0])
    inner = (np.abs(x1) < 1.5) & (np.abs(x2) < 1.5)
    smooth = inner & (np.abs(braking) > 0.1) & (np.abs(x1) > 0.1) & (np.abs(s * x2 - horizon / 2) > 0.15)
    # WENO5 is not monotone: near the kinks it overshoots by up to ~0.01 (hj_reachability does too)
    assert np.abs(v - exact)[smooth].max() < 0.012
    assert np.abs(v - exact)[smooth].mean() < 1e-3
    assert np.abs(v - exact)[inner].max() < 0.05
    # BRT: reachable iff full braking gets x1 into [-r, r] within T
    brt_exact = np.minimum(np.abs(x1), braking) <= r
    margin = inner & (np.abs(np.minimum(np.abs(x1), braking) - r) > 0.05)
    assert np.array_equal((v <= 0)[margin], brt_exact[margin])


def test_first_order_scheme_keeps_the_maximum_principle():
    """Monotone (first-order Lax-Friedrichs) updates never take V below min l away from the edges."""
    horizon, r = 0.5, 0.2
    grid = Grid((-2.0, -2.5), (2.0, 2.5), (41, 51))
    target = Rectangle((-r,), (r,), dims=(0,), exact=False)
    vf = solve(DoubleIntegrator(), grid, target, horizon, "liveness", accuracy="low", progress=False)
    x = grid.states(np.float64)
    inner = (np.abs(x[..., 0]) < 1.5) & (np.abs(x[..., 1]) < 1.5)
    v = np.asarray(vf.values[0])
    assert v[inner].min() >= -r - 1e-6
    assert v[inner].min() <= -r + 1e-6  # and the reachable region is at -r


@pytest.mark.slow  # 3 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize(("accuracy", "min_ratio", "finest"), [
    ("low", 1.8, 0.015),  # first order
    ("medium", 3.0, 1e-3),  # ENO2 + RK2: second order
    ("high", 3.0, 2e-4),
    ("very_high", 5.0, 2e-5),  # WENO5 + RK3: down to float32 rounding on the 161 grid
])
def test_error_shrinks_under_refinement(accuracy, min_ratio, finest):
    """Errors away from the kink, and of the BRT radius, for the simple-motion cone on 41, 81, 161 nodes."""
    errors, radius_errors = [], []
    horizon, r = 0.5, 0.5
    for n in (41, 81, 161):
        grid, v, exact, rho = simple_motion_liveness(n, horizon, r, SolverSettings.with_accuracy(accuracy))
        smooth = (np.abs(rho - horizon) > 0.2) & (rho < 1.7) & (rho > 0.9)
        errors.append(np.abs(v - exact)[smooth].max())
        # the BRT radius along the positive x axis, from the zero crossing of V
        row = v[n // 2, n // 2:]
        xs = grid.coordinate_vector(1)[n // 2:]
        k = int(np.argmax(row > 0))
        crossing = xs[k - 1] - row[k - 1] * (xs[k] - xs[k - 1]) / (row[k] - row[k - 1])
        radius_errors.append(abs(crossing - (r + horizon)))
    errors = np.array(errors)
    assert errors[0] / errors[1] > min_ratio, errors
    assert errors[1] / errors[2] > (1.5 if accuracy == "very_high" else min_ratio), errors
    assert errors[-1] < finest
    assert max(radius_errors) < 0.04
    assert radius_errors[2] < radius_errors[1] < radius_errors[0]


# ---- against hj_reachability ----------------------------------------------------------------------
