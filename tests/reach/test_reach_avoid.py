"""Reach-avoid and time-varying targets and obstacles in the grid solver (Fisac et al. 2015),
checked against closed forms of simple motion (x' = u, ||u|| <= 1) and against the static solver."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from _systems import SimpleMotion

from hjgym.reach import Convergence, Grid, SolverSettings, solve
from hjgym.sets import Sphere

GRID = Grid((-2.0, -2.0), (2.0, 2.0), (61, 61))
H = 4.0 / 60  # the grid spacing


def _states():
    return GRID.states(np.float64)


def moving_disk(centre0, velocity, radius):
    """|x - c(t)| - r for the disk c(t) = c0 + v t: a function of (x, t)."""
    c0, v = jnp.asarray(centre0, jnp.float32), jnp.asarray(velocity, jnp.float32)

    def distance(x, t):
        return jnp.linalg.norm(x - (c0 + v * t)) - radius

    return distance


def exact_moving_target(x, t, centre0, velocity, radius, horizon):
    """V(x, t) of reaching the moving disk: in the disk's frame y = x - c(t) moves as y' = u - v,
    so after s seconds y lies in the ball of radius s around y - s v, and
    V = min_{s in [0, T - t]} max(|y - s v| - s, 0) - r."""
    y = x - (np.asarray(centre0) + np.asarray(velocity) * t)
    s = np.linspace(0.0, horizon - t, 2001)
    d = np.linalg.norm(y[..., None, :] - s[:, None] * np.asarray(velocity), axis=-1) - s
    return np.maximum(d, 0.0).min(axis=-1) - radius


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
def test_a_moving_target_matches_the_moving_frame():
    c0, v, r, horizon = (-0.5, 0.0), (0.5, 0.0), 0.3, 1.0
    vf = solve(SimpleMotion(), GRID, moving_disk(c0, v, r), horizon, "liveness", times=3, progress=False)
    assert not vf.is_time_invariant and vf.metadata["time_varying_boundary"]
    x = _states()
    inner = np.all(np.abs(x) < 1.6, axis=-1)
    for k, t in enumerate(np.asarray(vf.times)):
        exact = exact_moving_target(x, float(t), c0, v, r, horizon)
        err = np.abs(np.asarray(vf.values[k]) - exact)[inner]
        # first-order kinks (the target's edge, the flat bottom) cost about a cell; elsewhere it is tight
        assert err.max() < H and err.mean() < 0.1 * H, (t, err.max(), err.mean())
        brt, exact_brt = np.asarray(vf.values[k]) <= 0, exact <= 0
        assert (brt & exact_brt).sum() / (brt | exact_brt).sum() > 0.97
    # the target at t = T sits where it has moved to: V(., T) = l(., T)
    np.testing.assert_allclose(vf.values[-1], np.linalg.norm(x - (np.array(c0) + np.array(v)), axis=-1) - r,
                               atol=1e-5)


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_a_moving_obstacle_keeps_v_at_its_l_when_the_evader_is_faster():
    """Safety against a disk moving at half the evader's speed: the evader can always open the
    distance (at 1 - 0.5 per second), so V(x, t) = l(x, t) = |x - c(t)| - r at every t."""
    c0, v, r, horizon = (0.0, -0.5), (0.0, 0.5), 0.4, 1.0
    vf = solve(SimpleMotion(), GRID, moving_disk(c0, v, r), horizon, "safety", times=5, progress=False)
    x = _states()
    inner = np.all(np.abs(x) < 1.5, axis=-1)
    for k, t in enumerate(np.asarray(vf.times)):
        exact = np.linalg.norm(x - (np.array(c0) + np.array(v) * float(t)), axis=-1) - r
        err = np.abs(np.asarray(vf.values[k]) - exact)[inner]
        # the VI's min with l of the moment wins at every step: float32 rounding of l's own scale
        assert err.max() < 1e-5 * np.abs(exact[inner]).max(), (t, err.max())


def test_reach_avoid_against_a_wall_is_max_of_reach_and_minus_o():
    """Target: the disk of radius 0.3 at the origin; obstacle: the half-plane x >= 1 (o = 1 - x).
    Every path starts at x, so V >= x - 1; the straight path to the target never comes nearer the
    wall than its start. So V = max(V_reach, x - 1), V_reach = max(|x| - (T - t), 0) - r."""
    r, horizon = 0.3, 0.8
    vf = solve(SimpleMotion(), GRID, Sphere((0.0, 0.0), r, dims=(0, 1)), horizon, "reach_avoid",
               obstacle=lambda x: 1.0 - x[0], times=3, progress=False)
    assert vf.metadata["mode"] == "reach_avoid" and vf.metadata["obstacle"]
    x = _states()
    rho = np.linalg.norm(x, axis=-1)
    for k, t in enumerate(np.asarray(vf.times)):
        exact = np.maximum(np.maximum(rho - (horizon - float(t)), 0.0) - r, x[..., 0] - 1.0)
        smooth = (np.abs(rho - (horizon - float(t))) > 0.15) & (rho < 1.6)
        err = np.abs(np.asarray(vf.values[k]) - exact)[smooth]
        assert err.max() < 0.05 * H, (t, err.max())
    # inside the obstacle nothing is reachable: V = -o > 0 there
    beyond = x[..., 0] > 1.0 + H
    assert np.all(np.asarray(vf.values[0])[beyond] > 0)


def test_reach_avoid_around_a_disk_keeps_out_its_shadow():
    """An obstacle disk between the start and the target: points behind it need the detour, so
    with just the straight distance in time they are not in {V <= 0}; points beside it are."""
    r, horizon = 0.2, 1.6
    obstacle = Sphere((0.0, 0.0), 0.5, dims=(0, 1))
    target = Sphere((1.2, 0.0), r, dims=(0, 1))
    vf = solve(SimpleMotion(), GRID, target, horizon, "reach_avoid", obstacle=obstacle, progress=False)
    v = np.asarray(vf.value(np.array([[-0.7, 0.0], [-0.2, 0.9], [0.0, 0.0], [1.2, 0.0]], np.float32)))
    # (-0.7, 0): straight 1.7 m, the detour round the disk about 2.1 m > T + r = 1.8 m
    # (-0.2, 0.9): 1.6 m in the clear; inside the obstacle: V = -o > 0; at the target: V = -r
    assert v[0] > 0 and v[1] < 0 and v[2] > 0.4 and v[3] == pytest.approx(-r, abs=0.02)


@pytest.mark.parametrize("kind", ["function of (x, t)", pytest.param("samples at the output times",
                                                                     marks=pytest.mark.slow)])
def test_a_standing_obstacle_gives_the_static_solve(kind):
    """An obstacle (and a target) given as time-varying but not moving is the static problem: the
    same value function, to float32 rounding."""
    obstacle = Sphere((0.0, 0.0), 0.5, dims=(0, 1))
    target = Sphere((1.2, 0.0), 0.2, dims=(0, 1))
    static = solve(SimpleMotion(), GRID, target, 1.0, "reach_avoid", obstacle=obstacle, times=3, progress=False)
    if kind == "function of (x, t)":
        o, l = moving_disk((0.0, 0.0), (0.0, 0.0), 0.5), moving_disk((1.2, 0.0), (0.0, 0.0), 0.2)
    else:
        grid_o = np.asarray(jnp.linalg.norm(jnp.asarray(_states(), jnp.float32), axis=-1) - 0.5)
        o, l = np.stack([grid_o] * 3), target
    moving = solve(SimpleMotion(), GRID, l, 1.0, "reach_avoid", obstacle=o, times=3, progress=False)
    assert moving.metadata["time_varying_boundary"]
    scale = float(np.abs(np.asarray(static.values)).max())
    np.testing.assert_allclose(moving.values, static.values, rtol=0, atol=1e-5 * scale)


def test_bad_reach_avoid_arguments_say_what_is_wrong():
    target = Sphere((0.0, 0.0), 0.3, dims=(0, 1))
    with pytest.raises(ValueError, match="needs an obstacle"):
        solve(SimpleMotion(), GRID, target, 1.0, "reach_avoid", progress=False)
    with pytest.raises(ValueError, match="obstacle applies to mode 'reach_avoid'; got mode 'safety'"):
        solve(SimpleMotion(), GRID, target, 1.0, "safety", obstacle=target, progress=False)
    with pytest.raises(ValueError, match="pass times, not convergence"):
        solve(SimpleMotion(), GRID, moving_disk((0, 0), (0.1, 0), 0.3), 1.0, "liveness",
              convergence=Convergence(1e-3), progress=False)
    with pytest.raises(ValueError, match="needs semantics 'vi'"):
        solve(SimpleMotion(), GRID, target, 1.0, "reach_avoid", obstacle=lambda x: 1.0 - x[0],
              settings=SolverSettings(semantics="hj_reachability"), progress=False)
    with pytest.raises(ValueError, match=r"obstacle array has shape \(2, 61, 61\); expected the grid's \(61, 61\) or "
                                         r"\(3, 61, 61\)"):
        solve(SimpleMotion(), GRID, target, 1.0, "reach_avoid", obstacle=np.zeros((2, 61, 61)), times=3,
              progress=False)
    with pytest.raises(ValueError, match="not finite everywhere on the grid at t = 1"):
        solve(SimpleMotion(), GRID, lambda x, t: jnp.where(t > 0.5, jnp.nan, x[0]), 1.0, "liveness", times=2,
              progress=False)
