"""Solver features: output times, monotonicity, convergence, periodic dimensions, settings, errors."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from _systems import SimpleMotion, iou

from hjgym.dynamics import ControlAffineDynamics, Dubins3D, param
from hjgym.reach import ACCURACY, Convergence, Grid, SolverSettings, solve
from hjgym.reach.grid.solver import evaluate_target
from hjgym.sets import Ball, Box, Sphere

DISK = Sphere((0.0, 0.0), 0.55, dims=(0, 1))
PLANE = Grid((-2.0, -2.0), (2.0, 2.0), (41, 41))

#: the fast loop runs one of each family of parametrized solves (one grid size, one setting)
SLOW = pytest.mark.slow


def dubins_grid(n_phi=24, n=31):
    return Grid((-1.5, -1.5, -math.pi), (1.5, 1.5, math.pi), (n, n, n_phi), periodic_dims=(2,))


FAST_DUBINS = Dubins3D.with_turn_rate(1.0, speed=1.0)


# ---- output times and monotonicity ------------------------------------------------------------


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("mode", ["safety", "liveness"])
def test_times_count_gives_ascending_snapshots_ending_at_the_target(mode):
    grid = dubins_grid()
    vf = solve(FAST_DUBINS, grid, DISK, 0.6, mode, times=4, progress=False)
    times = np.asarray(vf.times)
    np.testing.assert_allclose(times, [0.0, 0.2, 0.4, 0.6], atol=1e-6)
    assert vf.values.shape == (4, *grid.shape)
    assert not vf.is_time_invariant
    l_grid = evaluate_target(DISK, grid)
    np.testing.assert_array_equal(np.asarray(vf.values[-1]), l_grid)  # V(., T) = l
    v = np.asarray(vf.values)
    assert np.all(v <= l_grid + 1e-6)  # the HJI-VI keeps the minimum of l over [t, T]
    assert np.any(v[0] < l_grid - 0.05)  # and something happened
    # the default returns V(., 0) only, equal to the first snapshot
    single = solve(FAST_DUBINS, grid, DISK, 0.6, mode, progress=False)
    assert single.values.shape == (1, *grid.shape) and single.is_time_invariant
    # (with other time steps: the snapshots shorten the steps to land on their times)
    np.testing.assert_allclose(np.asarray(single.values[0]), v[0], atol=2e-3)
    assert iou(np.asarray(single.values[0]) <= 0, v[0] <= 0) > 0.99
    assert single.metadata["mode"] == mode and single.metadata["horizon"] == 0.6


@pytest.mark.slow  # 12 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("mode", ["safety", "liveness"])
@pytest.mark.parametrize(("semantics", "accuracy"), [("hj_reachability", "very_high"), ("vi", "low")])
def test_value_is_nonincreasing_in_the_time_to_go(mode, semantics, accuracy):
    """The exact V(x, t) = (max-min over inputs of) min over [t, T] of l only decreases with T - t.
    hj_reachability's clamp H <- min(H, 0) makes this hold exactly; with the VI a monotone
    (first-order) scheme keeps it away from the edges. (WENO5 with the VI overshoots near the
    kinks of l, by ~0.02 here, so it is not checked.)"""
    grid = dubins_grid()
    vf = solve(FAST_DUBINS, grid, DISK, 0.6, mode, times=4, accuracy=None,
               settings=SolverSettings.with_accuracy(accuracy, semantics=semantics), progress=False)
    v = np.asarray(vf.values)
    if semantics == "vi":  # the extrapolated edges feed in a little growth, up to 6 nodes deep in 0.6 s
        v = v[:, 6:-6, 6:-6, :]
    assert np.all(v[:-1] <= v[1:] + 1e-6)
    assert np.any(v[0] < v[-1] - 0.05)


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
def test_explicit_times_are_kept_exactly():
    vf = solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", times=[0.25, 1.0, 0.0, 0.7], progress=False)
    np.testing.assert_allclose(np.asarray(vf.times), [0.0, 0.25, 0.7, 1.0], atol=1e-6)
    rho = np.linalg.norm(PLANE.states(np.float64), axis=-1)
    for k, t in enumerate([0.0, 0.25, 0.7]):
        tau = 1.0 - t
        exact = np.maximum(rho - tau, 0.0) - 0.55
        mask = (np.abs(rho - tau) > 0.2) & (rho < 1.7)
        assert np.abs(np.asarray(vf.values[k]) - exact)[mask].max() < 5e-3


def test_target_as_array_equals_target_as_function():
    grid = dubins_grid()
    a = solve(FAST_DUBINS, grid, DISK, 0.5, "safety", progress=False)
    b = solve(FAST_DUBINS, grid, evaluate_target(DISK, grid), 0.5, "safety", progress=False)
    c = solve(FAST_DUBINS, grid, lambda x: jnp.linalg.norm(x[:2]) - 0.55, 0.5, "safety", progress=False)
    np.testing.assert_array_equal(np.asarray(a.values), np.asarray(b.values))
    np.testing.assert_allclose(np.asarray(a.values), np.asarray(c.values), atol=1e-6)


def test_value_is_positively_homogeneous_in_the_target():
    """H is 1-homogeneous in p, so V[c l] = c V[l]; a steep l (c = 1e4) must not overflow the schemes."""
    grid = dubins_grid()
    base = np.asarray(solve(FAST_DUBINS, grid, DISK, 0.5, "safety", progress=False).values[0])
    scaled = np.asarray(solve(FAST_DUBINS, grid, lambda x: 1e4 * DISK(x), 0.5, "safety", progress=False).values[0])
    assert np.all(np.isfinite(scaled))
    np.testing.assert_allclose(scaled / 1e4, base, atol=2e-3)
    assert np.array_equal(scaled <= 0, base <= 0) or iou(scaled <= 0, base <= 0) > 0.995


# ---- convergence ---------------------------------------------------------------------------------


@pytest.mark.slow  # 8 s on 2 cores: past the fast loop's budget of 3 s a test
def test_convergence_stops_when_the_value_settles():
    """Disturbance faster than the control (1.5 vs 0.5): V falls to -r everywhere once the front has
    crossed the domain (corner distance 2.83 at speed 1), then stops changing."""
    dyn = SimpleMotion(control_set=Ball.centered(2, 0.5), disturbance_set=Ball.centered(2, 1.5))
    vf = solve(dyn, PLANE, DISK, 20.0, "safety", convergence=Convergence(tol=1e-3, window=0.25), progress=False)
    stats = vf.metadata["stats"]
    assert stats["converged_at"] is not None
    assert 2.8 <= stats["converged_at"] <= 4.5
    assert stats["tau_reached"] == stats["converged_at"] < 20.0
    assert stats["last_change"] < 1e-3
    assert vf.metadata["horizon"] == stats["converged_at"]
    assert vf.is_time_invariant and vf.values.shape == (1, 41, 41)
    np.testing.assert_allclose(np.asarray(vf.values[0]), -0.55, atol=2e-3)
    # the tolerance shorthand
    again = solve(dyn, PLANE, DISK, 20.0, "safety", convergence=1e-3, progress=False)
    assert again.metadata["convergence"]["tol"] == 1e-3
    assert again.metadata["stats"]["converged_at"] is not None


def test_convergence_immediately_when_the_controller_wins():
    dyn = SimpleMotion(control_set=Ball.centered(2, 1.0), disturbance_set=Ball.centered(2, 0.5))
    vf = solve(dyn, PLANE, DISK, 10.0, "safety", convergence=Convergence(tol=1e-4, window=0.5), progress=False)
    assert vf.metadata["stats"]["converged_at"] == 0.5
    np.testing.assert_allclose(np.asarray(vf.values[0]), evaluate_target(DISK, PLANE), atol=1e-6)


def test_no_convergence_reports_none_and_runs_to_the_horizon():
    vf = solve(SimpleMotion(), PLANE, DISK, 0.5, "liveness", convergence=Convergence(1e-6, 0.1), progress=False)
    assert vf.metadata["stats"]["converged_at"] is None
    assert vf.metadata["stats"]["tau_reached"] == pytest.approx(0.5)


@pytest.mark.parametrize("n_phi", [24, pytest.param(28, marks=SLOW), pytest.param(40, marks=SLOW)])
def test_dubins_avoid_converges_whatever_the_periodic_axis_length(n_phi):
    """The Dubins avoid-disk BRT settles after about 1.75 s. The last axis is padded to a multiple
    of 8 lanes internally; the padding must not take part in the convergence check. (With an odd
    number of headings, WENO5 keeps V inside the obstacle, at the cone tip of l, creeping by
    ~5e-3 / s; that is what `Convergence.band` is for.)"""
    vf = solve(FAST_DUBINS, dubins_grid(n_phi), DISK, 10.0, "safety", convergence=Convergence(1e-3, 0.25),
               progress=False)
    converged_at = vf.metadata["stats"]["converged_at"]
    assert converged_at is not None and 1.0 <= converged_at <= 3.0
    assert 0.10 < vf.brt_fraction() < 0.2


def test_convergence_band_measures_near_the_zero_level_only():
    """With a band the check ignores V far from 0: it can only stop sooner."""
    dyn = SimpleMotion(control_set=Ball.centered(2, 0.5), disturbance_set=Ball.centered(2, 1.5))
    plain = solve(dyn, PLANE, DISK, 20.0, "safety", convergence=Convergence(1e-3, 0.25), progress=False)
    band = solve(dyn, PLANE, DISK, 20.0, "safety", convergence=Convergence(1e-3, 0.25, band=0.05), progress=False)
    assert band.metadata["stats"]["converged_at"] <= plain.metadata["stats"]["converged_at"]
    assert band.metadata["convergence"]["band"] == 0.05


# ---- periodic dimensions -----------------------------------------------------------------------------


class Spinner(ControlAffineDynamics):
    """x' = u (|u| <= 0.5), phi' = omega: transport around the periodic coordinate."""

    omega: jnp.ndarray = param(2.0)
    control_set: Box = Box.symmetric(0.5)
    disturbance_set: Box | None = None
    state_names = ("x", "phi")
    angle_dims = (1,)

    def drift(self, s):
        return jnp.stack([jnp.zeros_like(s[0]), self.omega + 0.0 * s[1]])

    def control_matrix(self, s):
        return jnp.array([[1.0], [0.0]], dtype=jnp.float32)


class SpinnerSwapped(Spinner):
    """The same system with the state ordered (phi, x)."""

    state_names = ("phi", "x")
    angle_dims = (0,)

    def drift(self, s):
        return jnp.stack([self.omega + 0.0 * s[0], jnp.zeros_like(s[1])])

    def control_matrix(self, s):
        return jnp.array([[0.0], [1.0]], dtype=jnp.float32)


def wrapped_disk(phi0, r=0.6, x_dim=0, phi_dim=1):
    def target(s):
        dphi = jnp.mod(s[phi_dim] - phi0 + math.pi, 2 * math.pi) - math.pi
        return jnp.sqrt(s[x_dim] ** 2 + dphi**2) - r

    return target


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("n_phi", [9, pytest.param(16, marks=SLOW), pytest.param(27, marks=SLOW)])
def test_periodic_shift_equivariance(n_phi):
    """Shifting the target by k nodes along the periodic axis shifts V by k nodes, also when the
    target straddles the seam at +-pi and for axis lengths that are not multiples of 8."""
    grid = Grid((-2.0, -math.pi), (2.0, math.pi), (41, n_phi), periodic_dims=(1,))
    dphi = grid.spacings[1]
    phi0, k = math.pi - 0.1, 3
    near_seam = solve(Spinner(), grid, wrapped_disk(phi0), 1.0, "liveness", progress=False)
    shifted = solve(Spinner(), grid, wrapped_disk(phi0 - k * dphi), 1.0, "liveness", progress=False)
    a, b = np.asarray(near_seam.values[0]), np.asarray(shifted.values[0])
    np.testing.assert_allclose(a, np.roll(b, k, axis=1), atol=1e-5)
    assert np.all(np.isfinite(a))
    # the transport carried the target round: the BRT has grown along phi
    assert (a <= 0).sum() > 1.5 * (evaluate_target(wrapped_disk(phi0), grid) <= 0).sum()


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("n_phi", [9, pytest.param(27, marks=SLOW)])
def test_periodic_axis_first_or_last_gives_the_same_value(n_phi):
    """The layout (which axis is periodic, which one is padded to the lane width) does not matter."""
    phi0 = math.pi - 0.1
    last = Grid((-2.0, -math.pi), (2.0, math.pi), (41, n_phi), periodic_dims=(1,))
    first = Grid((-math.pi, -2.0), (math.pi, 2.0), (n_phi, 41), periodic_dims=(0,))
    a = solve(Spinner(), last, wrapped_disk(phi0), 1.0, "liveness", progress=False)
    b = solve(SpinnerSwapped(), first, wrapped_disk(phi0, x_dim=1, phi_dim=0), 1.0, "liveness", progress=False)
    np.testing.assert_allclose(np.asarray(a.values[0]), np.asarray(b.values[0]).T, atol=1e-5)


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_dubins_value_independent_of_angle_when_target_is():
    """A target that depends on the heading alone gives a V that does not depend on x, y (the
    problem is invariant under translations), and that is symmetric about phi = 0 like the target."""
    grid = dubins_grid(16)
    vf = solve(Dubins3D.with_turn_rate(0.5, speed=0.5), grid, lambda s: jnp.cos(s[2]) - 0.5, 0.5, "safety",
               progress=False)
    v = np.asarray(vf.values[0])
    np.testing.assert_allclose(v, np.broadcast_to(v[15:16, 15:16, :], v.shape), atol=1e-5)
    np.testing.assert_allclose(v[0, 0, 1:], v[0, 0, 1:][::-1], atol=1e-5)


# ---- settings ------------------------------------------------------------------------------------------


def test_semantics_vi_and_hj_reachability_give_the_same_brt():
    grid = dubins_grid(24)
    vi = solve(FAST_DUBINS, grid, DISK, 1.0, "safety", settings=SolverSettings(semantics="vi"), progress=False)
    hjr = solve(FAST_DUBINS, grid, DISK, 1.0, "safety", settings=SolverSettings(semantics="hj_reachability"),
                progress=False)
    a, b = np.asarray(vi.values[0]), np.asarray(hjr.values[0])
    assert iou(a <= 0, b <= 0) > 0.98
    assert np.abs(a - b)[np.abs(a) < 0.1].max() < 0.05
    assert vi.metadata["settings"]["semantics"] == "vi"
    assert hjr.metadata["settings"]["semantics"] == "hj_reachability"


@pytest.mark.slow  # 3 s on 2 cores: past the fast loop's budget of 3 s a test
def test_all_accuracy_presets_agree_and_are_recorded():
    grid = dubins_grid(24)
    reference = np.asarray(solve(FAST_DUBINS, grid, DISK, 0.8, "safety", accuracy="very_high",
                                 progress=False).values[0])
    for name, (scheme, integrator) in ACCURACY.items():
        vf = solve(FAST_DUBINS, grid, DISK, 0.8, "safety", accuracy=name, progress=False)
        v = np.asarray(vf.values[0])
        assert np.all(np.isfinite(v))
        assert vf.metadata["settings"]["scheme"] == scheme
        assert vf.metadata["settings"]["integrator"] == integrator
        assert iou(v <= 0, reference <= 0) > 0.93, name
    assert set(ACCURACY) == {"low", "medium", "high", "very_high"}


@pytest.mark.parametrize("kwargs", [{"dissipation": "global"}, pytest.param({"boundary": "extrapolate"}, marks=SLOW),
                                    {"cfl": 0.3}, pytest.param({"integrator": "rk2", "scheme": "weno5"}, marks=SLOW)])
def test_other_settings_run_and_agree(kwargs):
    grid = dubins_grid(24)
    reference = np.asarray(solve(FAST_DUBINS, grid, DISK, 0.8, "safety", progress=False).values[0])
    vf = solve(FAST_DUBINS, grid, DISK, 0.8, "safety", settings=SolverSettings(**kwargs), progress=False)
    v = np.asarray(vf.values[0])
    assert iou(v <= 0, reference <= 0) > 0.95
    if "cfl" in kwargs:  # a smaller CFL number: more, shorter steps
        assert vf.metadata["stats"]["dt_max"] == pytest.approx(0.4 * solve(
            FAST_DUBINS, grid, DISK, 0.8, "safety", progress=False).metadata["stats"]["dt_max"])


def test_time_step_follows_the_cfl_condition():
    grid = dubins_grid(24)
    vf = solve(FAST_DUBINS, grid, DISK, 0.8, "safety", progress=False)
    dx, dy, dphi = grid.spacings
    phi = grid.coordinate_vector(2)
    rate = np.max(np.abs(np.sin(phi)) / dx + np.abs(np.cos(phi)) / dy) + 1.0 / dphi
    assert vf.metadata["stats"]["dt_max"] == pytest.approx(0.75 / rate, rel=1e-4)
    assert vf.metadata["stats"]["steps"] == math.ceil(0.8 / vf.metadata["stats"]["dt_max"] - 1e-9)


# ---- bad inputs ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("kwargs", "pattern"), [
    ({"scheme": "weno7"}, r"upwind scheme 'weno7'.*first_order.*weno5"),
    ({"integrator": "rk4"}, r"time integrator 'rk4'.*rk1.*rk2.*rk3"),
    ({"dissipation": "lllf"}, r"dissipation 'lllf'.*global.*local"),
    ({"semantics": "brs"}, r"semantics 'brs'.*hj_reachability.*vi"),
    ({"boundary": "periodic"}, r"boundary condition 'periodic'.*extrapolate"),
    ({"cfl": 0.0}, "cfl"),
    ({"cfl": 1.5}, "cfl"),
])
def test_bad_settings_raise(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        SolverSettings(**kwargs)


def test_unknown_accuracy_lists_presets():
    with pytest.raises(ValueError, match=r"accuracy 'ultra'.*high.*low.*medium.*very_high"):
        SolverSettings.with_accuracy("ultra")
    with pytest.raises(ValueError, match="accuracy 'ultra'"):
        solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", accuracy="ultra", progress=False)


@pytest.mark.parametrize(("call", "pattern"), [
    (lambda: solve(Dubins3D(), PLANE, DISK, 1.0, "safety"), r"grid has 2 dimensions but Dubins3D has 3 states"),
    (lambda: solve(SimpleMotion(), PLANE, np.zeros((41, 40)), 1.0, "liveness"), r"target array has shape \(41, 40\)"),
    (lambda: solve(SimpleMotion(), PLANE, np.full((41, 41), np.nan), 1.0, "liveness"), "not finite"),
    (lambda: solve(SimpleMotion(), PLANE, lambda x: jnp.log(x[0]), 1.0, "liveness"), "not finite"),
    (lambda: solve(SimpleMotion(), PLANE, lambda x: x, 1.0, "liveness"), "scalar per state"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 0.0, "liveness"), "horizon"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, -1.0, "liveness"), "horizon"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, float("nan"), "liveness"), "horizon"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", times=[0.0, 1.5]), r"times must lie in \[0"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", times=[-0.1]), r"times must lie in \[0"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", times=[]), "times"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", times=1), ">= 2"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 1.0, "reach"), r"unknown mode 'reach'.*safety.*liveness"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", times=3, convergence=1e-3), "convergence"),
    (lambda: solve(SimpleMotion(), PLANE, DISK, 1.0, "liveness", settings=SolverSettings(), accuracy="low"),
     "either settings or accuracy"),
    (lambda: solve(SimpleMotion(), Grid((-1, -1), (1, 1), (5, 41)), DISK, 1.0, "liveness"),
     r"grid dimension 0 has 5 nodes; scheme weno5 needs >= 7"),
    (lambda: Convergence(tol=0.0), "tol > 0"),
    (lambda: Convergence(tol=1e-3, window=-1.0), "window > 0"),
    (lambda: Convergence(tol=1e-3, band=0.0), "convergence"),
], ids=["grid-dims", "target-shape", "target-nan", "target-fn-nan", "target-fn-vector", "horizon-zero",
        "horizon-negative", "horizon-nan", "times-past-horizon", "times-negative", "times-empty", "times-one",
        "mode-unknown", "times-and-convergence", "settings-and-accuracy", "grid-too-small", "convergence-tol",
        "convergence-window", "convergence-band"])
def test_bad_inputs_raise_clear_errors(call, pattern):
    with pytest.raises(ValueError, match=pattern):
        call()


@pytest.mark.parametrize(("args", "pattern"), [
    (((0.0, 0.0), (1.0, 1.0), (10,)), "differ in length"),
    (((0.0,), (0.0,), (10,)), "lo < hi"),
    (((0.0,), (np.inf,), (10,)), "lo < hi"),
    (((0.0,), (1.0,), (2,)), "at least 3 nodes"),
    (((0.0, 0.0), (1.0, 1.0), (10, 10), (2,)), "periodic dimension 2"),
])
def test_bad_grids_raise(args, pattern):
    with pytest.raises(ValueError, match=pattern):
        Grid(*args)


def test_grid_conventions_match_hj_reachability():
    g = Grid((0.0, -math.pi), (1.0, math.pi), (5, 8), periodic_dims=(1,))
    np.testing.assert_allclose(g.coordinate_vector(0), [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(g.coordinate_vector(1), -math.pi + 2 * math.pi / 8 * np.arange(8))
    assert g.spacings == pytest.approx((0.25, 2 * math.pi / 8))
    assert g.states().shape == (5, 8, 2) and g.size == 40 and g.ndim == 2
    assert g.is_periodic == (False, True)
    assert g.cell_volume() == pytest.approx(0.25 * 2 * math.pi / 8)
    h = Grid.from_spacing((0.0, -math.pi), (1.0, math.pi), (0.1, 2 * math.pi / 20), periodic_dims=(1,))
    assert h.shape == (11, 20)
    assert Grid(**{k: v for k, v in g.describe().items()}) == g
