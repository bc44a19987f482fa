"""The liveness filters on a reach-avoid value function with a moving obstacle: from inside
{V < epsilon} they reach the target and never touch the obstacle, under nominals that try to
make them fail (straight at the target through the obstacle's path, straight at the obstacle)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _systems import SimpleMotion

from hjgym.dynamics import rk4_step
from hjgym.filters import level as level_module
from hjgym.filters import make_filter
from hjgym.filters.level import LevelSettings, cached_safe_level, reach_avoid_level
from hjgym.reach import Grid, solve

GOAL, GOAL_R = np.array([1.2, 0.0], np.float32), 0.2
OBST_C0, OBST_V, OBST_R = np.array([0.2, -1.2], np.float32), np.array([0.0, 0.9], np.float32), 0.35
HORIZON, DT = 3.0, 0.02


def obstacle(x, t):
    """A disk crossing the straight line from the start region to the goal (o <= 0 inside)."""
    return jnp.linalg.norm(x - (OBST_C0 + OBST_V * t)) - OBST_R


def target(x):
    return jnp.linalg.norm(x - GOAL) - GOAL_R


@pytest.fixture(scope="module")
def problem():
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (81, 81))
    vf = solve(SimpleMotion(), grid, target, HORIZON, "reach_avoid", obstacle=obstacle, times=31,
               progress=False).with_options(out_of_domain="clamp")
    return SimpleMotion(), vf


def _towards(point, x):
    d = point - x
    return d / jnp.maximum(jnp.linalg.norm(d), 1e-6)


NOMINALS = {
    "greedy": lambda x, t: _towards(GOAL, x),  # straight at the goal, through the obstacle's path
    "obstacle-seeking": lambda x, t: _towards(OBST_C0 + OBST_V * t, x),
}


@eqx.filter_jit  # the nominal and the step count are static, the filter's arrays are arguments
def _rollout(dyn, flt, nominal, x0, steps):
    def one(x):
        def body(carry, _):
            x, t = carry
            u, _ = flt(x, nominal(x, t), t)
            x_next = rk4_step(lambda y: dyn(y, u), x, DT)
            return (x_next, t + DT), (target(x_next), obstacle(x_next, t + DT))

        _, (ls, os) = jax.lax.scan(body, (x, jnp.float32(0.0)), None, length=steps)
        return ls.min(), os.min()

    return jax.vmap(one)(x0)


@pytest.mark.slow  # 1,000 closed-loop runs; the fast loop keeps the margin check below
@pytest.mark.parametrize("nominal", list(NOMINALS))
def test_reach_avoid_filters_reach_the_goal_and_miss_the_moving_obstacle(problem, level, nominal):
    dyn, vf = problem
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.9, 1.9, (20000, 2)).astype(np.float32)
    v0 = np.asarray(vf.value(pts, 0.0))
    o0 = np.asarray(jax.vmap(lambda x: obstacle(x, 0.0))(jnp.asarray(pts)))
    l0 = np.asarray(jax.vmap(target)(jnp.asarray(pts)))
    # inside the reach-avoid set with room to spare, not yet at the goal, on the far side of the obstacle's path
    x0 = pts[(v0 < -0.1) & (o0 > 0.1) & (l0 > 0.3) & (pts[:, 0] < 0.0)][:200]
    assert len(x0) == 200
    steps = int(round(HORIZON / DT))
    nom = NOMINALS[nominal]
    free = make_filter("none", dyn, vf, mode="reach_avoid")
    _, o_free = _rollout(dyn, free, nom, jnp.asarray(x0), steps)
    if nominal == "greedy":
        assert np.mean(np.asarray(o_free) <= 0) > 0.2, "the greedy nominal alone should run into the obstacle"
    filters = {
        "pi*": make_filter("reach", dyn, vf, mode="reach_avoid", step=DT),
        "lr": make_filter("lr", dyn, vf, mode="reach_avoid", epsilon=-0.05, step=DT),
        "slr": make_filter("slr", dyn, vf, mode="reach_avoid", epsilon=-0.05, step=DT),
        "sb1": make_filter("sb", dyn, vf, mode="reach_avoid", gamma=1.0, epsilon=-0.05, step=DT),
        # at the verified level, no margin of the user's
        "lr at the level": make_filter("lr", dyn, vf, mode="reach_avoid", level=level.level, step=DT),
        "sb1 at the level": make_filter("sb", dyn, vf, mode="reach_avoid", gamma=1.0, level=level.level, step=DT),
    }
    for name, flt in filters.items():
        l_min, o_min = (np.asarray(a) for a in _rollout(dyn, flt, nom, jnp.asarray(x0), steps))
        assert np.all(o_min > 0), f"{name}: {np.sum(o_min <= 0)} of 200 runs touched the obstacle ({o_min.min():.4f})"
        assert np.all(l_min <= 0), f"{name}: {np.sum(l_min > 0)} of 200 runs missed the goal ({l_min.max():.4f})"


def test_a_reach_avoid_filter_without_a_margin_is_refused(problem):
    """At level + epsilon = 0 the switch rides the obstacle's edge: measured on the greedy nominal
    above, the sampled-data LR at epsilon 0 touched the obstacle in 56 of 200 runs (by up to 2.6
    cm) and the continuous one in 91. So a reach-avoid LR, SLR or SB needs level + epsilon < 0."""
    dyn, vf = problem
    for name, params in (("lr", {}), ("slr", {"epsilon": 0.0}), ("sb", {"gamma": 1.0})):
        with pytest.raises(ValueError, match="reach-avoid filter needs level \\+ epsilon < 0"):
            make_filter(name, dyn, vf, mode="reach_avoid", **params)
    make_filter("lr", dyn, vf, mode="reach_avoid", epsilon=-0.01)
    make_filter("reach", dyn, vf, mode="reach_avoid")  # pi* has no switch to ride the edge


LEVEL_SETTINGS = LevelSettings(horizon=1.0, time_stride=0.5)


@pytest.fixture(scope="module")
def level(problem):
    dyn, vf = problem
    return reach_avoid_level(dyn, vf, target, obstacle, DT, LEVEL_SETTINGS)


def test_the_reach_avoid_level_is_found_from_fallback_rollouts(problem, level):
    """The level is < 0 and passes both checks: at the level none of the fallback's rollouts from
    the band touches the moving disk, and it lies below the interpolation floor, which here is its
    closed form: o is a distance (slope 1) on a 0.05 m grid, moving 0.9 m/s between snapshots
    0.1 s apart, so between the nodes o can lie below -V by 0.05 / 2 + 0.05 / 2 + 0.9 * 0.1 / 2 =
    0.095 (the sampled LR at V = -0.003, where the rollouts alone put the level, touched the disk
    in 4 of 200 runs). Levels closer to 0 than the floor are not rolled out, c = 0 among them."""
    dyn, vf = problem
    assert level.mode == "reach_avoid" and level.level is not None and -0.3 < level.level < 0, level.summary()
    assert level.failing_at_zero is None and level.min_l > 0 and level.nodes_checked > 100, level.summary()
    assert level.interpolation_floor == pytest.approx(0.095, abs=0.003)
    assert level.level < -level.interpolation_floor
    values = np.asarray(vf.values)
    share = np.sum((values > level.level) & (values <= 0)) / np.sum(values <= 0)
    assert level.domain_share == pytest.approx(share, abs=0.05)  # over the checked output times
    assert "reach-avoid level c = " in level.summary()


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_the_reach_avoid_level_is_cached_under_the_obstacle_s_values(problem, level, tmp_path):
    dyn, vf = problem
    first = cached_safe_level(dyn, vf, target, DT, tmp_path, settings=LEVEL_SETTINGS, obstacle=obstacle)
    assert first.level == level.level and len(list(tmp_path.glob("safe-level-*.json"))) == 1

    def slower(x, t):  # another obstacle, as a plain function too: its values tell it apart
        return jnp.linalg.norm(x - (OBST_C0 + 0.5 * OBST_V * t)) - OBST_R

    fp = level_module.level_fingerprint
    assert fp(dyn, vf, target, DT, LEVEL_SETTINGS, obstacle=slower) != first.fingerprint
    assert fp(dyn, vf, target, DT, LEVEL_SETTINGS, obstacle=obstacle) == first.fingerprint
    assert fp(dyn, vf, target, DT, LevelSettings(horizon=1.0, time_stride=0.25), obstacle=obstacle) != first.fingerprint
    assert cached_safe_level(dyn, vf, target, DT, tmp_path, settings=LEVEL_SETTINGS, obstacle=obstacle) == first
