"""Filter invariants and closed-loop safety/liveness on grid value functions."""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjgym.dynamics import Dubins3D
from hjgym.filters import (
    LeastRestrictive,
    ReachabilityController,
    SmoothBlending,
    SmoothLeastRestrictive,
    make_filter,
)
from hjgym.problems import DUBINS_LAYOUT, get_problem
from hjgym.reach import Convergence, Grid, solve
from hjgym.sets import Sphere

EPS = 0.05


@pytest.fixture(scope="module")
def dubins():
    """The Dubins-in-clutter safety value function on a 61 x 161 x 91 grid (about 9 s to solve), for
    the closed-loop tests whose margins were measured on it."""
    problem = get_problem("dubins").with_grid((61, 161, 91))
    vf = problem.solve(progress=False).with_options(out_of_domain="clamp")
    return problem, vf


@pytest.fixture(scope="module")
def dubins_small(dubins_vf):
    """The problem on the tests' 21 x 51 x 31 grid and the session's value function of it
    (conftest.py): enough for the invariants, which hold for any value function."""
    return get_problem("dubins").with_grid(tuple(dubins_vf.grid.shape)), dubins_vf


def _safe_starts(problem, vf, n, rng, margin=0.15):
    lay = DUBINS_LAYOUT
    out = []
    while len(out) < n:
        x = np.column_stack([rng.uniform(0, lay.width, 4 * n), rng.uniform(0, lay.length, 4 * n),
                             rng.uniform(-math.pi, math.pi, 4 * n)]).astype(np.float32)
        ok = np.asarray(vf.value(x)) > margin
        out.extend(x[ok])
    return np.asarray(out[:n])


def _rk4(dyn, x, u, dt):
    # written out here, not hjgym.dynamics.rk4_step: the held-step tests compare the filters'
    # (library) RK4 predictions against this independent one
    k1 = dyn(x, u)
    k2 = dyn(x + 0.5 * dt * k1, u)
    k3 = dyn(x + 0.5 * dt * k2, u)
    k4 = dyn(x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _rollout(dyn, flt, nominal, x0, steps, dt, key, t0=0.0):
    """Batched closed loop with zero-order hold; returns states (N, steps + 1, n) and actions."""
    keys = jax.random.split(key, x0.shape[0])
    xs, us = _rollout_jit(dyn, flt, nominal, jnp.asarray(x0), keys, steps, dt, jnp.float32(t0))
    return np.asarray(xs), np.asarray(us)


@eqx.filter_jit
def _rollout_jit(dyn, flt, nominal, x0, keys, steps, dt, t0):
    # the dynamics and the filter are arguments, not closures: filters of one class with other
    # parameters (SB's gamma, the margins) reuse one compilation; steps, dt and nominal are static
    def one(x, key):
        def body(carry, k):
            x, t = carry
            u_nom = nominal(x, k)
            if flt is None:
                u = u_nom
            else:
                u, _ = flt(x, u_nom, t)
            x_next = _rk4(dyn, x, u, dt)
            return (x_next, t + dt), (x_next, u)

        _, (xs, us) = jax.lax.scan(body, (x, t0), jax.random.split(key, steps))
        return jnp.concatenate([x[None], xs]), us

    return jax.vmap(one)(x0, keys)


def _min_l(target, xs):
    """The smallest l(x) along each trajectory of a (N, steps + 1, n) batch."""
    n = xs.shape[-1]
    return np.asarray(jax.vmap(target)(jnp.asarray(xs.reshape(-1, n)))).reshape(xs.shape[:2]).min(axis=1)


@functools.cache  # one function per turn bound: a static argument of _rollout_jit, compiled once
def _random_nominal(turn):
    return lambda x, k: jax.random.uniform(k, (1,), minval=-turn, maxval=turn)


@functools.cache
def _obstacle_seeking(turn):
    """Turn towards the nearest circle obstacle's centre: drives into the obstacles."""
    centres = jnp.asarray([[cx, cy] for cx, cy, _ in DUBINS_LAYOUT.circles], jnp.float32)

    def nominal(x, k):
        d = centres - x[:2]
        c = centres[jnp.argmin(jnp.sum(d * d, axis=1))] - x[:2]
        desired = jnp.arctan2(c[0], c[1])  # heading measured from the y axis
        err = jnp.arctan2(jnp.sin(desired - x[2]), jnp.cos(desired - x[2]))
        return jnp.clip(3.0 * err, -turn, turn)[None]

    return nominal


# ---- invariants ------------------------------------------------------------------------------
@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_least_restrictive_returns_nominal_exactly_above_epsilon(dubins_small):
    problem, vf = dubins_small
    rng = np.random.default_rng(0)
    flt = LeastRestrictive(problem.dynamics, vf, "safety", epsilon=EPS)
    lay = DUBINS_LAYOUT
    x = np.column_stack([rng.uniform(0, lay.width, 2000), rng.uniform(0, lay.length, 2000),
                         rng.uniform(-math.pi, math.pi, 2000)]).astype(np.float32)
    u_nom = rng.uniform(-0.75, 0.75, (2000, 1)).astype(np.float32)
    u, info = eqx.filter_jit(flt)(x, u_nom)
    v = np.asarray(vf.value(x))
    above = v > EPS
    assert above.sum() > 200 and (~above).sum() > 200
    np.testing.assert_array_equal(np.asarray(u)[above], u_nom[above])
    assert not np.any(np.asarray(info.intervened)[above])
    # below the margin it applies pi* exactly
    u_star, _ = ReachabilityController(problem.dynamics, vf, "safety")(x, u_nom)
    np.testing.assert_array_equal(np.asarray(u)[~above], np.asarray(u_star)[~above])


@pytest.mark.slow  # 12 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("name,params", [
    ("least_restrictive", {"epsilon": EPS}),
    ("smooth_least_restrictive", {"epsilon": EPS}),
    ("smooth_least_restrictive", {"epsilon": EPS, "equality": True}),
    ("smooth_blending", {"gamma": 0.0}),
    ("smooth_blending", {"gamma": 2.0}),
    ("reach", {}),
])
def test_filtered_actions_within_bounds_and_finite(dubins_small, name, params):
    problem, vf = dubins_small
    rng = np.random.default_rng(1)
    flt = make_filter(name, problem.dynamics, vf, **params)
    x = np.column_stack([rng.uniform(-0.5, 2.5, 3000), rng.uniform(-0.5, 6.0, 3000),
                         rng.uniform(-7, 7, 3000)]).astype(np.float32)  # also outside the grid
    u_nom = rng.uniform(-3.0, 3.0, (3000, 1)).astype(np.float32)  # also outside the bounds
    u, info = eqx.filter_jit(flt)(x, u_nom)
    u = np.asarray(u)
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u) <= 0.75 + 1e-6)


@pytest.mark.slow
def test_smooth_blending_tends_to_smooth_lr_as_gamma_grows(dubins):
    problem, vf = dubins
    rng = np.random.default_rng(2)
    x = _safe_starts(problem, vf, 500, rng, margin=0.01)
    u_nom = rng.uniform(-0.75, 0.75, (500, 1)).astype(np.float32)
    slr, _ = SmoothLeastRestrictive(problem.dynamics, vf, "safety", epsilon=0.0)(x, u_nom)
    gaps = []
    for gamma in (0.1, 1.0, 10.0, 1e4):
        sb, _ = SmoothBlending(problem.dynamics, vf, "safety", gamma=gamma)(x, u_nom)
        gaps.append(float(np.max(np.abs(np.asarray(sb) - np.asarray(slr)))))
    assert gaps[0] > 0.1  # a small gamma does change the nominal action
    assert all(b <= a + 1e-6 for a, b in zip(gaps, gaps[1:], strict=False))
    assert gaps[-1] < 1e-5


@pytest.fixture(scope="module")
def converged_disk():
    """Dubins avoiding one disk in open space: V converges (about a half turn, 4.2 s)."""
    dyn = Dubins3D()
    grid = Grid((-2.0, -2.0, -math.pi), (2.0, 2.0, math.pi), (61, 61, 41), periodic_dims=(2,))
    vf = solve(dyn, grid, Sphere((0.0, 0.0), 0.5, dims=(0, 1)), 10.0, "safety",
               convergence=Convergence(tol=1e-4, window=0.2), progress=False)
    return dyn, vf.with_options(out_of_domain="clamp")


@pytest.mark.slow
def test_smooth_blending_gamma_zero_keeps_value_nondecreasing(converged_disk):
    dyn, vf = converged_disk
    assert vf.metadata["stats"]["converged_at"] is not None
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-1.5, 1.5, 4000), rng.uniform(-1.5, 1.5, 4000),
                           rng.uniform(-math.pi, math.pi, 4000)]).astype(np.float32)
    x = pts[np.asarray(vf.value(pts)) > 0.05][:1000]
    # Away from the kinks of V (where the one-sided gradients agree): at a kink the gradient of
    # the paper's section VII-B does not exist and no linear constraint describes dV/dt.
    g_left = np.asarray(vf.with_options(gradient_scheme="left").gradient(x))
    g_right = np.asarray(vf.with_options(gradient_scheme="right").gradient(x))
    smooth = np.linalg.norm(g_left - g_right, axis=1) < 0.1
    assert smooth.mean() > 0.8
    u_nom = rng.uniform(-0.75, 0.75, (len(x), 1)).astype(np.float32)
    u, info = SmoothBlending(dyn, vf, "safety", gamma=0.0)(x, u_nom)
    constraint = np.asarray(info.constraint)
    feasible = ~np.asarray(info.fallback)
    # where the set is non-empty the applied action keeps dV/dt >= 0 exactly (to rounding) ...
    assert np.all(constraint[feasible] >= -1e-5)
    # ... and where it is empty (H of the converged V is 0 up to its discretisation error) the
    # fallback pi* maximises dV/dt, which is then within that error of 0
    assert np.all(constraint[smooth] >= -0.05)
    # one explicit step agrees: V does not decrease faster than the discretisation error,
    # while the unfiltered random actions do decrease it much faster
    dt = 0.01
    step = jax.vmap(dyn.__call__)
    dv_filtered = (np.asarray(vf.value(x + dt * np.asarray(step(x, u)))) - np.asarray(vf.value(x))) / dt
    dv_nominal = (np.asarray(vf.value(x + dt * np.asarray(step(x, u_nom)))) - np.asarray(vf.value(x))) / dt
    assert dv_filtered[smooth].min() > -0.05
    assert dv_nominal[smooth].min() < -0.2


# ---- closed loop: safety -----------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("nominal_kind", ["random", "obstacle_seeking"])
def test_closed_loop_filters_never_enter_obstacles(dubins, nominal_kind):
    """200 safe starts, 10 s at a 0.025 s zero-order hold. The sampled-data filters (step = the
    hold, see `hjgym.filters.filters._ValueFilter`) never touch an obstacle: LR, SLR and SB with
    the margin epsilon = 0.05, and SB even without it. The continuous-time SB without the margin
    (the paper's filter applied at a finite step) does enter them: the held step's second-order
    error settles it below the zero level (section VII-A)."""
    problem, vf = dubins
    rng = np.random.default_rng(4)
    x0 = _safe_starts(problem, vf, 200, rng)
    nominal = _random_nominal(0.75) if nominal_kind == "random" else _obstacle_seeking(0.75)
    target = problem.target
    dyn = problem.dynamics
    steps, dt = 400, 0.025  # 10 s

    xs, _ = _rollout(dyn, None, nominal, x0, steps, dt, jax.random.PRNGKey(1))
    assert np.mean(_min_l(target, xs) <= 0) > 0.3, "the unfiltered policy should collide"

    filters = {
        "lr": LeastRestrictive(dyn, vf, "safety", epsilon=EPS, step=dt),
        "slr": SmoothLeastRestrictive(dyn, vf, "safety", epsilon=EPS, step=dt),
        "sb0.5": SmoothBlending(dyn, vf, "safety", gamma=0.5, epsilon=EPS, step=dt),
        "sb2": SmoothBlending(dyn, vf, "safety", gamma=2.0, epsilon=EPS, step=dt),
        "sb10": SmoothBlending(dyn, vf, "safety", gamma=10.0, epsilon=EPS, step=dt),
        "sb2 epsilon=0": SmoothBlending(dyn, vf, "safety", gamma=2.0, step=dt),
    }
    for name, flt in filters.items():
        xs, _ = _rollout(dyn, flt, nominal, x0, steps, dt, jax.random.PRNGKey(1))
        l_min = _min_l(target, xs)
        assert np.all(l_min > 0), f"{name}: {np.sum(l_min <= 0)} of 200 runs entered an obstacle, by up to " \
                                  f"{-l_min.min():.4f} m"
    xs, _ = _rollout(dyn, SmoothBlending(dyn, vf, "safety", gamma=2.0), nominal, x0, steps, dt,
                     jax.random.PRNGKey(1))
    assert np.mean(_min_l(target, xs) <= 0) > 0.2, "the continuous-time SB without a margin should graze obstacles"


@pytest.mark.slow  # margins measured on the 61 x 161 x 91 grid
def test_sampled_data_smooth_blending_holds_the_discrete_condition(dubins):
    """With a step, SB's projection makes the held step's end state satisfy the discrete condition
    V(x_1) - V(x_0) >= -delta gamma (V(x_0) - epsilon) up to the one correction's remainder, where
    the continuous-time filter only makes the linear prediction satisfy it."""
    problem, vf = dubins
    dyn, dt, gamma = problem.dynamics, 0.025, 2.0
    rng = np.random.default_rng(9)
    x = _safe_starts(problem, vf, 4000, rng, margin=0.0)
    x = x[np.asarray(vf.value(x)) < 0.1]  # near the boundary, where the constraint binds
    u_nom = rng.uniform(-0.75, 0.75, (len(x), 1)).astype(np.float32)

    def shortfall(flt):
        u, info = eqx.filter_jit(flt)(x, u_nom)
        ends = jax.vmap(lambda a, b: _rk4(dyn, a, b, dt))(jnp.asarray(x), u)
        v0, v1 = np.asarray(vf.value(x)), np.asarray(vf.value(ends))
        projected = np.asarray(info.branch) == 1
        return (v1 - v0 + dt * gamma * v0)[projected]

    sampled, continuous = shortfall(SmoothBlending(dyn, vf, "safety", gamma=gamma, step=dt)), \
        shortfall(SmoothBlending(dyn, vf, "safety", gamma=gamma))
    assert len(sampled) > 1000
    # measured (61 x 161 x 91 grid, gamma 2): continuous 14% of the projected decisions miss the
    # condition by more than 1e-5, by up to 2.9e-3; sampled-data 1%, by up to 2.4e-4 (what is
    # left: the interpolant's slope changes between the first answer and the corrected one)
    assert np.mean(continuous < -1e-5) > 0.08 and continuous.min() < -1e-3
    assert np.mean(sampled < -1e-5) < 0.03, np.mean(sampled < -1e-5)
    assert sampled.min() > continuous.min() / 5, (sampled.min(), continuous.min())


@pytest.mark.slow  # margins measured on the 61 x 161 x 91 grid
def test_sampled_data_reachability_controller_is_the_best_held_step(dubins):
    """pi* with a step picks, among the gradient's control and the box's vertices, the one whose
    held step ends at the highest V; it never does worse than the gradient's pi* over the step."""
    problem, vf = dubins
    dyn, dt = problem.dynamics, 0.025
    rng = np.random.default_rng(10)
    x = _safe_starts(problem, vf, 3000, rng, margin=0.0)
    x = x[np.asarray(vf.value(x)) < 0.1]
    u0 = np.zeros((len(x), 1), np.float32)
    end_value = {}
    for key, step in (("gradient", None), ("sampled", dt)):
        u, _ = ReachabilityController(dyn, vf, "safety", step=step)(x, u0)
        ends = jax.vmap(lambda a, b: _rk4(dyn, a, b, dt))(jnp.asarray(x), u)
        end_value[key] = np.asarray(vf.value(ends))
        if step is not None:
            assert set(np.round(np.unique(np.asarray(u)), 6)) <= {-0.75, 0.0, 0.75}
    held = jax.vmap(lambda a, c: _rk4(dyn, a, c, dt), in_axes=(0, None))
    candidates = [np.asarray(vf.value(held(jnp.asarray(x), jnp.array([c], jnp.float32)))) for c in (-0.75, 0.75)]
    np.testing.assert_allclose(end_value["sampled"], np.maximum(np.maximum(*candidates), end_value["gradient"]),
                               atol=1e-6)
    assert np.all(end_value["sampled"] >= end_value["gradient"] - 1e-6)
    assert np.sum(end_value["sampled"] > end_value["gradient"] + 1e-4) >= 3  # at kinks they differ (0.4% here)


def test_step_is_validated(dubins_small):
    problem, vf = dubins_small
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="control step must be a positive"):
            SmoothBlending(problem.dynamics, vf, "safety", gamma=1.0, step=bad)
    assert float(make_filter("lr", problem.dynamics, vf, epsilon=EPS, step=0.1).step) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="takes parameters"):
        make_filter("cbf", problem.dynamics, target=problem.target, gain=1.0, step=0.1)


@pytest.mark.parametrize("name,params,message", [
    ("lr", {"epsilon": float("nan")}, "epsilon must be a finite number; got nan"),
    ("slr", {"epsilon": float("nan")}, "epsilon must be a finite number; got nan"),
    ("sb", {"gamma": 1.0, "epsilon": float("nan")}, "epsilon must be a finite number; got nan"),
    ("lr", {"epsilon": -0.05}, "epsilon must be >= 0; got -0.05"),
    ("slr", {"epsilon": -0.05}, "epsilon must be >= 0; got -0.05"),
    ("sb", {"gamma": 1.0, "epsilon": -0.05}, "epsilon must be >= 0; got -0.05"),
    ("sb", {"gamma": float("inf")}, "gamma must be a finite number; got inf"),
    ("sb", {"gamma": float("nan")}, "gamma must be a finite number; got nan"),
], ids=["lr-eps-nan", "slr-eps-nan", "sb-eps-nan", "lr-eps-negative", "slr-eps-negative", "sb-eps-negative",
        "sb-gamma-inf", "sb-gamma-nan"])
def test_filter_parameters_are_validated_by_the_filter(dubins_small, name, params, message):
    """NaN margins silently turned LR and SLR off (every comparison with NaN is False), a negative
    safety margin waits until V < 0, gamma = inf accepts anything: each is refused where the filter
    is built, so make_filter, the wrapper, the harness and the CLI all get the same error."""
    problem, vf = dubins_small
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        make_filter(name, problem.dynamics, vf, **params)
    cls = {"lr": LeastRestrictive, "slr": SmoothLeastRestrictive, "sb": SmoothBlending}[name]
    with pytest.raises(ValueError, match=message):
        cls(problem.dynamics, vf, "safety", **params)


def test_negative_margin_is_legal_for_liveness(dubins_small):
    problem, vf = dubins_small
    flt = LeastRestrictive(problem.dynamics, vf, "liveness", epsilon=-0.1)
    assert float(flt.epsilon) == pytest.approx(-0.1)
    with pytest.raises(ValueError, match="CBF: gain must be a finite number; got inf"):
        make_filter("cbf", problem.dynamics, target=problem.target, gain=float("inf"))


@pytest.mark.slow
def test_one_sided_gradients_restore_smooth_blending_at_a_kink(converged_disk):
    """The paper's section VII-B: driving straight at the disk on its symmetry axis, a left and a
    right turn are equally good, V has a kink in the heading, and its central gradient in phi is
    (to rounding) zero, so SB's constraint says nothing about the turn and its set is empty: it
    falls back to pi*. The left and right one-sided gradients see the two turns
    (slopes of opposite signs), and SB's projection is feasible again, with a turn of each side
    well inside the control bound (bench/kink_gradients.py runs the episodes)."""
    dyn, vf = converged_disk
    x, zero = jnp.asarray([0.0, -1.5, 0.0], jnp.float32), jnp.zeros(1, jnp.float32)
    central = SmoothBlending(dyn, vf, "safety", gamma=2.0)
    for _ in range(200):  # drive straight until SB (central) first intervenes: the kink
        _, info = central(x, zero)
        if bool(info.intervened):
            break
        x = x + 0.05 * dyn(x, zero)
    assert bool(info.intervened) and float(info.value) > 0, "SB never engaged before the disk"
    slopes, actions = {}, {}
    for scheme in ("central", "left", "right"):
        v = vf.with_options(gradient_scheme=scheme)
        slopes[scheme] = float(v.gradient(x)[2])
        u, info = SmoothBlending(dyn, v, "safety", gamma=2.0)(x, zero)
        actions[scheme] = (float(u[0]), bool(info.fallback))
    scale = max(abs(slopes["left"]), abs(slopes["right"]))
    assert scale > 0.05 and abs(slopes["central"]) < 1e-3 * scale, slopes
    assert slopes["left"] * slopes["right"] < 0, slopes
    # falls back to pi* (bang-bang on the rounding's sign; the centre of the box if the slope is exactly 0)
    pi_star = float(ReachabilityController(dyn, vf, "safety")(x, zero)[0][0])
    assert actions["central"][1] and actions["central"][0] == pi_star, (actions, pi_star)
    assert not actions["left"][1] and not actions["right"][1], actions
    assert actions["left"][0] * actions["right"][0] < 0 and max(abs(actions["left"][0]),
                                                                 abs(actions["right"][0])) < 0.5, actions


@pytest.mark.slow
def test_margin_matters_at_the_boundary(converged_disk):
    """Section VII-A on one disk: with epsilon = 0, SLR switches too late and enters the obstacle
    (the paper's simulations), while SB's approach to the boundary only grazes it, within the
    time step's second-order error; with the margin it does not touch it (continuous-time
    filters here; the sampled-data ones are tested above)."""
    dyn, vf = converged_disk
    target = Sphere((0.0, 0.0), 0.5, dims=(0, 1))
    rng = np.random.default_rng(6)
    pts = np.column_stack([rng.uniform(-1.2, 1.2, 4000), rng.uniform(-1.2, 1.2, 4000),
                           rng.uniform(-math.pi, math.pi, 4000)]).astype(np.float32)
    x0 = pts[np.asarray(vf.value(pts)) > 0.15][:200]

    def seek(x, k):  # drive at the disk's centre
        desired = jnp.arctan2(-x[0], -x[1])
        err = jnp.arctan2(jnp.sin(desired - x[2]), jnp.cos(desired - x[2]))
        return jnp.clip(3.0 * err, -0.75, 0.75)[None]

    def min_l(flt):
        xs, _ = _rollout(dyn, flt, seek, x0, 400, 0.025, jax.random.PRNGKey(1))
        return _min_l(target, xs)

    assert np.mean(min_l(None) < -0.3) > 0.9
    assert min_l(SmoothLeastRestrictive(dyn, vf, "safety", epsilon=0.0)).min() < -0.01
    for gamma in (0.5, 2.0):
        assert min_l(SmoothBlending(dyn, vf, "safety", gamma=gamma)).min() > -1e-3
    assert min_l(SmoothLeastRestrictive(dyn, vf, "safety", epsilon=EPS)).min() > 0


# ---- closed loop: liveness ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def dubins_reach():
    dyn = Dubins3D(speed=1.0)
    grid = Grid((-2.5, -2.5, -math.pi), (2.5, 2.5, math.pi), (51, 51, 41), periodic_dims=(2,))
    target = Sphere((0.0, 0.0), 0.4, dims=(0, 1))
    vf = solve(dyn, grid, target, 2.0, "liveness", times=21, progress=False).with_options(out_of_domain="clamp")
    return dyn, target, vf


@pytest.mark.slow
@pytest.mark.parametrize("sampled", [False, True])
def test_closed_loop_liveness_reaches_target(dubins_reach, sampled):
    """Liveness on a time-varying V: every filter reaches the target from 200 starts inside the
    BRT, as continuous-time filters and as sampled-data ones (step = the 0.01 s hold)."""
    dyn, target, vf = dubins_reach
    assert not vf.is_time_invariant
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-2.3, 2.3, 4000), rng.uniform(-2.3, 2.3, 4000),
                           rng.uniform(-math.pi, math.pi, 4000)]).astype(np.float32)
    v0 = np.asarray(vf.value(pts, 0.0))
    l0 = np.asarray(jax.vmap(target)(jnp.asarray(pts)))
    x0 = pts[(v0 < -0.1) & (l0 > 0.2)][:200]
    assert len(x0) == 200
    steps, dt = 200, 0.01  # the 2 s horizon
    nominal = _random_nominal(0.75)

    xs, _ = _rollout(dyn, None, nominal, x0, steps, dt, jax.random.PRNGKey(2))
    reached_nominal = _min_l(target, xs) <= 0
    assert reached_nominal.mean() < 0.5, "the random nominal policy alone should mostly fail"

    step = dt if sampled else None
    filters = {
        "lr": LeastRestrictive(dyn, vf, "liveness", epsilon=-0.05, step=step),
        "slr": SmoothLeastRestrictive(dyn, vf, "liveness", epsilon=-0.05, step=step),
        "sb1": SmoothBlending(dyn, vf, "liveness", gamma=1.0, step=step),
        "sb10": SmoothBlending(dyn, vf, "liveness", gamma=10.0, epsilon=-0.05, step=step),
        "pi*": ReachabilityController(dyn, vf, "liveness", step=step),
    }
    for name, flt in filters.items():
        xs, _ = _rollout(dyn, flt, nominal, x0, steps, dt, jax.random.PRNGKey(2))
        l_min = _min_l(target, xs)
        assert np.all(l_min <= 0), f"{name}: {np.sum(l_min > 0)} of 200 trajectories missed the target"


def test_make_filter_rejects_unknown_names_and_parameters(dubins_small):
    problem, vf = dubins_small
    with pytest.raises(ValueError, match="unknown filter 'smooth'.*smooth_blending"):
        make_filter("smooth", problem.dynamics, vf)
    with pytest.raises(ValueError, match="takes parameters"):
        make_filter("least_restrictive", problem.dynamics, vf, gamma=2.0)
    with pytest.raises(ValueError, match="gamma must be >= 0; got -1.0"):
        make_filter("smooth_blending", problem.dynamics, vf, gamma=-1.0)
    with pytest.raises(ValueError, match="mode"):
        make_filter("smooth_blending", problem.dynamics, vf, mode="avoid", gamma=1.0)


def test_one_table_of_filter_names_for_make_filter_the_wrapper_and_the_harness(dubins_small):
    """The paper's names ("LR", "SB", "pi*") in any case mean the same filter everywhere."""
    from hjgym.filters import ALIASES, FILTER_PARAMS, FILTERS, ReachabilityController, SmoothBlending, filter_key
    from hjgym.harness.specs import FILTER_ALIASES, FilterSpec

    problem, vf = dubins_small
    assert FILTER_PARAMS == {name: params for name, (_, params) in FILTERS.items()}
    assert all(isinstance(make_filter(name, problem.dynamics, vf, target=problem.target), FILTERS[name][0])
               for name in FILTER_PARAMS)
    assert FILTER_ALIASES.items() >= ALIASES.items()
    assert isinstance(make_filter("SB", problem.dynamics, vf, gamma=2.0), SmoothBlending)
    assert isinstance(make_filter("pi*", problem.dynamics, vf), ReachabilityController)
    for name in ("LR", "slr", "Sb", "pi*", "PI_STAR", "reach", "cbf"):
        assert filter_key(name) == FilterSpec.make(name).name
    assert filter_key("blend") is None


# ---- the CBF baseline --------------------------------------------------------------------------
@pytest.mark.slow
def test_cbf_baseline_on_one_disk_and_its_singularity():
    """The order-2 CBF on l (Dubins car, one disk, nominal: drive straight) steers around the disk
    from every start off the disk's axis at gain 1, and goes through it head on, where the turn
    rate has no effect on dpsi/dt (beta = 0: the high-order CBF's singularity), reporting the
    fallback; at gain 4 it turns too late (the turn-rate bound), which it may: it is the baseline."""
    dyn = Dubins3D()
    disk = Sphere((0.0, 0.0), 0.5, dims=(0, 1))
    starts = np.array([[dx, -1.5, 0.0] for dx in np.linspace(-0.4, 0.4, 17)], np.float32)
    head_on = np.abs(starts[:, 0]) < 1e-6
    straight = lambda x, k: jnp.zeros(1)  # noqa: E731
    xs, _ = _rollout(dyn, None, straight, starts, 1000, 0.01, jax.random.PRNGKey(0))
    assert np.all(_min_l(disk, xs) < 0)
    cbf = make_filter("cbf", dyn, target=disk, gain=1.0, order=2)
    xs, _ = _rollout(dyn, cbf, straight, starts, 1000, 0.01, jax.random.PRNGKey(0))
    l_min = _min_l(disk, xs)
    assert np.all(l_min[~head_on] > 0.05) and np.all(l_min[head_on] < -0.4)
    _, info = cbf(jnp.asarray(xs[head_on][0]), jnp.zeros((xs.shape[1], 1)))
    assert np.any(np.asarray(info.fallback))  # reported, not hidden
    xs, _ = _rollout(dyn, make_filter("cbf", dyn, target=disk, gain=4.0, order=2), straight, starts, 1000, 0.01,
                     jax.random.PRNGKey(0))
    assert np.sum(_min_l(disk, xs) < 0) > 8


def test_cbf_rejects_a_target_with_a_non_finite_gradient():
    class Kinked(Sphere):
        def __call__(self, x):
            return jnp.sqrt(jnp.abs(x[0])) + x[1] - 1.0  # infinite slope at x[0] = 0

    flt = make_filter("cbf", Dubins3D(), target=Kinked((0.0, 0.0), 1.0, dims=(0, 1)), gain=1.0, order=1)
    with pytest.raises(Exception, match="CBF: the barrier"):
        jax.block_until_ready(flt(jnp.array([0.0, 0.5, 0.0]), jnp.zeros(1)))
    u, _ = flt(jnp.array([0.3, 0.5, 0.0]), jnp.zeros(1))  # finite elsewhere
    assert np.all(np.isfinite(np.asarray(u)))


@pytest.mark.slow
def test_sampled_data_least_restrictive_switches_one_step_early(dubins):
    """With a step, LR keeps the nominal action exactly where V > epsilon and the nominal held
    step ends at V > epsilon, and applies the sampled-data pi* everywhere else."""
    problem, vf = dubins
    dyn, dt = problem.dynamics, 0.1
    rng = np.random.default_rng(11)
    x = _safe_starts(problem, vf, 3000, rng, margin=-1.0)
    u_nom = rng.uniform(-0.75, 0.75, (len(x), 1)).astype(np.float32)
    u, _ = eqx.filter_jit(LeastRestrictive(dyn, vf, "safety", epsilon=EPS, step=dt))(x, u_nom)
    ends = jax.vmap(lambda a, b: _rk4(dyn, a, b, dt))(jnp.asarray(x), jnp.asarray(u_nom))
    keep = (np.asarray(vf.value(x)) > EPS) & (np.asarray(vf.value(ends)) > EPS)
    early = (np.asarray(vf.value(x)) > EPS) & ~keep
    assert keep.sum() > 300 and early.sum() > 30
    np.testing.assert_array_equal(np.asarray(u)[keep], u_nom[keep])
    u_star, _ = ReachabilityController(dyn, vf, "safety", step=dt)(x, u_nom)
    np.testing.assert_array_equal(np.asarray(u)[~keep], np.asarray(u_star)[~keep])
