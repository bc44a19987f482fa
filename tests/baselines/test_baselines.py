"""Nominal controllers: the protocol adapters, the MPC costs, MPPI and the shooting MPC on every environment."""

from __future__ import annotations

import math

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest

import hjgym  # noqa: F401  (registers the environments)
from hjgym.baselines import (
    MPPI,
    SB3Controller,
    ShootingMPC,
    as_controller,
    default_nominal,
    make_controller,
    make_cost,
    reset_controller,
)
from hjgym.baselines.mppi import MPPIConfig, mppi_update
from hjgym.baselines.polytrig import PolynomialTrigDynamics, polynomial_trig
from hjgym.baselines.rollout import make_integrator, rollout_cost, rollout_states, shift_plan
from hjgym.baselines.shooting import ShootingConfig
from hjgym.envs import ENVIRONMENTS

ENV_IDS = sorted(ENVIRONMENTS)


# ---- the protocol ---------------------------------------------------------------------------
class FakeModel:
    """Anything with SB3's predict signature."""

    def __init__(self):
        self.calls = []

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        self.calls.append((np.array(obs), state, None if episode_start is None else episode_start.copy(),
                           deterministic))
        return np.array([obs[0] * 0.1], np.float32), (state or 0) + 1


def test_as_controller_keeps_callables_and_wraps_models():
    def policy(obs):
        return np.zeros(1)

    assert as_controller(policy) is policy
    model = FakeModel()
    ctrl = as_controller(model, obs_transform=lambda o: 2 * o)
    assert isinstance(ctrl, SB3Controller)
    a = ctrl(np.array([1.0, 2.0], np.float32))
    np.testing.assert_allclose(a, [0.2])
    obs, state, start, deterministic = model.calls[-1]
    np.testing.assert_allclose(obs, [2.0, 4.0])
    assert deterministic and state is None and start.tolist() == [True]
    ctrl(np.array([1.0, 2.0], np.float32))
    assert model.calls[-1][1] == 1 and model.calls[-1][2].tolist() == [False]  # the recurrent state is kept
    ctrl.reset(seed=3)
    ctrl(np.array([1.0, 2.0], np.float32))
    assert model.calls[-1][1] is None and model.calls[-1][2].tolist() == [True]
    with pytest.raises(TypeError, match="not a controller"):
        as_controller(42)
    with pytest.raises(TypeError, match="predict"):
        SB3Controller(object())
    reset_controller(policy, seed=1)  # no reset: nothing happens


def test_random_controller_is_reproducible_and_in_bounds():
    env = gym.make("hjgym/Blimp-v0")
    a, b = make_controller("random", env, seed=5), make_controller("random", env, seed=5)
    first = [a(None) for _ in range(20)]
    assert all(np.array_equal(x, b(None)) for x in first)
    assert all(env.action_space.contains(x) for x in first)
    a.reset(seed=5)
    assert np.array_equal(a(None), first[0])
    assert np.array_equal(make_controller("zero", env)(None), [0.0, 0.0])


# ---- costs -----------------------------------------------------------------------------------
def test_cost_presets_follow_the_paper():
    rocket = make_cost("rocket_landing")
    x = jnp.array([-50.0, 60.0, 0.1, 0.0, 0.0, 0.0])
    u = jnp.array([30.0, 40.0])
    expected = 50.0 + math.sqrt((50 - 20) ** 2 + (60 - 20) ** 2)  # eq. mpc_cost_liveness
    assert float(rocket.stage(x, u)) == pytest.approx(expected, rel=1e-5)
    blimp = make_cost("blimp_goal")
    assert float(blimp.stage(jnp.array([7.0, 7.0, 0.0, 1.0]), jnp.zeros(2))) == pytest.approx(3.0, rel=1e-5)
    dubins = make_cost("dubins_goal", control_weight=0.0)
    assert float(dubins.terminal(jnp.array([1.0, 2.0, 0.0]))) == pytest.approx(5.0 * 3.0, rel=1e-5)
    with pytest.raises(ValueError, match="blimp_goal"):
        make_cost("nope")
    with pytest.raises(ValueError, match="rocket_landing"):
        make_cost("rocket_landing", gaol=1)
    with pytest.raises(ValueError, match="one entry per dim"):
        make_cost("goal_distance", goal=(1.0, 2.0), dims=(0,))


def test_rollout_and_shift():
    dyn = hjgym.dynamics.Dubins3D()
    step = make_integrator("euler", 0.1)
    plan = jnp.zeros((10, 1))
    cost = make_cost("goal_distance", goal=(0.0, 0.3), dims=(0, 1))
    # straight up the y axis at 0.3 m/s from the origin: distances |0.03 k - 0.3|
    expected = sum(abs(0.03 * k - 0.3) for k in range(1, 11))
    assert float(rollout_cost(dyn, cost, step, jnp.zeros(3), plan)) == pytest.approx(expected, abs=1e-4)
    p = jnp.arange(4.0)[:, None]
    assert shift_plan(p)[:, 0].tolist() == [1.0, 2.0, 3.0, 3.0]
    with pytest.raises(ValueError, match="rk4"):
        make_integrator("midpoint", 0.1)


def test_configs_validate():
    with pytest.raises(ValueError, match="mppi"):
        MPPIConfig(mode="cem")
    with pytest.raises(ValueError, match="samples"):
        MPPIConfig(samples=0)
    with pytest.raises(ValueError, match="temperature"):
        MPPIConfig(temperature=0.0)
    with pytest.raises(ValueError, match="euler"):
        MPPIConfig(integrator="leapfrog")
    with pytest.raises(ValueError, match="'fast'"):
        MPPIConfig(trig="fast")
    with pytest.raises(ValueError, match="decay"):
        ShootingConfig(decay=1.5)
    with pytest.raises(ValueError, match="whole multiple"):
        MPPI(hjgym.dynamics.Blimp4D(), make_cost("blimp_goal"), MPPIConfig(dt=0.07), control_dt=0.05)


# ---- polynomial sin/cos in the rollouts --------------------------------------------------------
SYSTEMS = [hjgym.dynamics.Blimp4D(), hjgym.dynamics.Rocket6D(), hjgym.dynamics.Dubins3D()]


@pytest.mark.slow  # 11 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("dyn", SYSTEMS, ids=lambda d: type(d).__name__)
def test_polynomial_trig_is_the_same_model_without_xla_sin_cos(dyn):
    import jax

    rng = np.random.default_rng(0)
    n, m = dyn.state_dim, dyn.control_dim
    xs = rng.uniform(-60, 60, (256, n)).astype(np.float32)  # angles far outside [-pi, pi] too
    us = np.asarray(dyn.control_set.project(jnp.asarray(rng.uniform(-300, 300, (256, m)), jnp.float32)))
    fast = PolynomialTrigDynamics(dyn)
    want = jax.vmap(dyn)(xs, us)
    got = jax.jit(jax.vmap(fast))(xs, us)
    scale = 1.0 + np.abs(np.asarray(want)) + np.max(np.abs(us))  # float32 round-off of the largest term
    assert np.max(np.abs(np.asarray(got) - np.asarray(want)) / scale) < 1e-6
    # the transformed call really has no sin/cos left, and the original has some
    assert {"sin", "cos"} <= set(_primitives(jax.make_jaxpr(dyn)(xs[0], us[0]).jaxpr))
    assert not {"sin", "cos"} & set(_primitives(jax.make_jaxpr(fast)(xs[0], us[0]).jaxpr))
    # it differentiates like the model (the rollouts of the shooting MPC need gradients)
    g_want = jax.grad(lambda x: jnp.sum(dyn(x, us[1]) ** 2))(jnp.asarray(xs[1]))
    g_got = jax.grad(lambda x: jnp.sum(fast(x, us[1]) ** 2))(jnp.asarray(xs[1]))
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), rtol=1e-4, atol=1e-3)
    assert fast.control_set is dyn.control_set


def test_polynomial_trig_shares_one_reduction_and_inlines_jit():
    import jax

    f = polynomial_trig(lambda a, b: jax.jit(lambda t: jnp.sin(t) * jnp.cos(t))(a) + jnp.cos(b))
    a, b = jnp.float32(0.3), jnp.linspace(-10, 10, 7, dtype=jnp.float32)
    np.testing.assert_allclose(np.asarray(f(a, b)), np.sin(0.3) * np.cos(0.3) + np.cos(np.asarray(b)), atol=1e-6)
    assert _primitives(jax.make_jaxpr(f)(a, b).jaxpr).count("round") == 2  # one range reduction per argument


def _primitives(jaxpr) -> list[str]:
    """The names of all primitives of ``jaxpr``, nested ones included."""
    from jax.extend import core as jcore

    names = []
    for eqn in jaxpr.eqns:
        names.append(eqn.primitive.name)
        for value in eqn.params.values():
            inner = getattr(value, "jaxpr", value)
            if isinstance(inner, jcore.Jaxpr):
                names += _primitives(inner)
    return names


@pytest.mark.slow
@pytest.mark.parametrize("case", ["blimp", "dubins", "rocket"])
def test_mppi_with_polynomial_trig_gives_the_same_plan(case):
    import jax

    dyn, cost, x0, dt = {
        "blimp": (hjgym.dynamics.Blimp4D(), make_cost("blimp_goal"), [2.0, 2.0, 2.0, -2.0], 0.05),
        "dubins": (hjgym.dynamics.Dubins3D(), make_cost("dubins_goal"), [1.0, 1.0, 1.6], 0.1),
        "rocket": (hjgym.dynamics.Rocket6D(), make_cost("rocket_landing"), [-70.0, 80.0, 0.3, 0.0, 0.0, 0.0], 0.01),
    }[case]
    x0 = jnp.asarray(x0, jnp.float32)
    # a temperature of the order of the sample costs' spread, so that many samples carry weight
    config = MPPIConfig(samples=256, horizon=25, temperature=5.0, trig="xla")
    plan = jnp.zeros((25, dyn.control_dim))
    key = jax.random.key(3)
    want, info_want = mppi_update(dyn, cost, config, dt, x0, plan, key)
    got, info_got = mppi_update(dyn, cost, config.replace(trig="polynomial"), dt, x0, plan, key)
    half = np.asarray(dyn.control_set.hi)
    assert np.max(np.abs(np.asarray(got) - np.asarray(want)) / half) < 1e-4
    assert float(info_got.cost_min) == pytest.approx(float(info_want.cost_min), rel=1e-5)
    assert float(info_got.plan_cost) < float(rollout_cost(dyn, cost, make_integrator("rk4", dt), x0, plan)) + 1e-3


# ---- MPPI ------------------------------------------------------------------------------------
@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
def test_mppi_update_is_pure_and_improves_on_its_warm_start():
    import jax

    dyn = hjgym.dynamics.Blimp4D()
    cost = make_cost("blimp_goal")
    x0 = jnp.array([2.0, 2.0, 2.0, -2.0])  # heading away from the goal
    plan = jnp.zeros((20, 2))
    config = MPPIConfig(samples=128, horizon=20, mode="best", temperature=0.5)
    key = jax.random.key(0)
    new, info = mppi_update(dyn, cost, config, 0.05, x0, plan, key)
    again, _ = mppi_update(dyn, cost, config, 0.05, x0, plan, key)
    assert np.array_equal(np.asarray(new), np.asarray(again))
    step = make_integrator("rk4", 0.05)
    assert float(rollout_cost(dyn, cost, step, x0, new)) <= float(rollout_cost(dyn, cost, step, x0, plan))
    assert float(info.plan_cost) == pytest.approx(float(info.cost_min), rel=1e-5)  # best mode returns the best
    assert bool(jnp.all(dyn.control_set.contains(new)))


@pytest.mark.slow
def test_mppi_is_deterministic_under_a_seed_and_batches():
    env = gym.make("hjgym/Blimp-v0")
    runs = []
    for seed in (1, 1, 2):
        ctrl = make_controller("mppi", env, seed=seed, samples=64)
        obs, _ = env.reset(seed=0)
        actions = []
        for _ in range(5):
            a = ctrl(obs)
            actions.append(a)
            obs, *_ = env.step(a)
        runs.append(np.array(actions))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
    ctrl = make_controller("mppi", env, samples=64)
    batch = np.stack([env.observation_space.sample() for _ in range(3)])
    actions = ctrl(batch)
    assert actions.shape == (3, 2) and all(env.action_space.contains(a) for a in actions)


def _episode_cost(env, controller, steps: int, seed: int = 0, state=None) -> float:
    """Mean per-step cost (minus the reward over dt: each env's reward is the nominal MPC's
    objective) over up to ``steps`` steps."""
    obs, _ = env.reset(seed=seed, options=None if state is None else {"state": state})
    reset_controller(controller, seed)
    total, n = 0.0, 0
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(controller(obs))
        total, n = total - reward, n + 1
        if terminated or truncated:
            break
    return total / (n * env.unwrapped.dt)


def _dubins_fast(ids):
    """The Dubins cars' cases stay in the fast loop; the blimp's and the rocket's (whose 4-D and 6-D
    MPPI compile longest) are under the slow marker."""
    return [e if "Dubins" in e else pytest.param(e, marks=pytest.mark.slow) for e in ids]


@pytest.mark.slow  # 8 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_mppi_lowers_the_cost_against_a_random_controller(env_id):
    kwargs = {} if "Rocket" in env_id else {"terminate_on_collision": False}
    env = gym.make(env_id, **kwargs)
    steps = 60 if "Blimp" in env_id else 200
    # the slow car from its start heads at the goal, as a random walk of its heading nearly does: start it sideways
    states = [(1.0, 1.0, math.pi / 2), (1.2, 2.5, -math.pi / 2)] if "Dubins" in env_id else [None, None]
    mppi = make_controller("mppi", env, samples=128)
    random = make_controller("random", env, seed=0)
    for seed, state in enumerate(states):
        assert _episode_cost(env, mppi, steps, seed, state) < 0.9 * _episode_cost(env, random, steps, seed, state)


# ---- the nominal controllers of the paper ------------------------------------------------------
@pytest.mark.parametrize("env_id", _dubins_fast(["hjgym/DubinsClutter-v0", "hjgym/Blimp-v0", "hjgym/RocketLanding-v0"]))
def test_the_mpc_nominal_violates_the_constraints_without_a_filter(env_id):
    env = gym.make(env_id)
    ctrl = default_nominal(env)
    obs, info = env.reset(seed=0)
    reset_controller(ctrl, 0)
    violations, done = 0.0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(ctrl(obs))
        violations += info["cost"]
        done = terminated or truncated
    assert violations > 0 and not info["is_success"]  # a collision (Dubins, blimp) or no landing (rocket)


def _rocket_lander(x0, dt: float, steps: int, arrive: float = 0.9) -> np.ndarray:
    """A plan that lands the rocket: the constant world-frame acceleration that takes it from rest at
    ``x0`` to (sign(y0) 10, 10) in ``arrive`` seconds, turned into body-frame thrust along the way."""
    g, alpha = 9.81, 0.3
    a = np.array([2 * (np.sign(x0[0]) * 10.0 - x0[0]) / arrive**2, 2 * (10.0 - x0[1]) / arrive**2 + g])
    x, plan = np.array(x0, np.float64), []
    for _ in range(steps):
        c, s = np.cos(x[2]), np.sin(x[2])
        u = np.clip([c * a[0] + s * a[1], -s * a[0] + c * a[1]], -250, 250)
        x = x + dt * np.array([x[3], x[4], x[5], c * u[0] - s * u[1], s * u[0] + c * u[1] - g, alpha * u[0]])
        plan.append(u)
    return np.asarray(plan, np.float32)


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_zero_thrust_is_the_true_optimum_of_the_paper_rocket_cost():
    """Why the paper's rocket MPC never lands: sum ||u|| + dist is minimised by not thrusting.

    Thrust u_i moves the position by at most dt^2 (j - i - 1) ||u_i|| at step j (Euler; rotation
    keeps the norm) and the distance term is 1-Lipschitz, so J(u) - J(0) >= (1 - dt^2 H (H - 1) / 2)
    sum ||u_i||: positive for any horizon under about 1.4 s (the paper's 1000 x 0.0005 s: 0.125).
    """
    import jax

    dyn, cost = hjgym.dynamics.Rocket6D(), make_cost("rocket_landing")
    x0 = np.array([-56.2, 42.5, 0.0, 0.0, 0.0, 0.0], np.float32)
    # the whole 1-s episode at the paper's step: a plan that lands costs far more than falling
    dt, steps = 0.0005, 2000
    step = make_integrator("euler", dt)
    lander = _rocket_lander(x0, dt, steps)
    states = np.asarray(rollout_states(dyn, step, jnp.asarray(x0), jnp.asarray(lander)))
    assert np.any((np.abs(states[:, 0]) < 20) & (states[:, 1] > 0) & (states[:, 1] < 20))  # it lands
    zero = jnp.zeros((steps, 2))
    j_zero, j_land = (float(rollout_cost(dyn, cost, step, jnp.asarray(x0), p)) for p in (zero, lander))
    assert j_land > 3 * j_zero
    # the bound, for random plans at the preset's horizon (50 steps of 0.01 s)
    dt, steps = 0.01, 50
    step = make_integrator("euler", dt)
    margin = 1 - dt**2 * steps * (steps - 1) / 2
    j0 = float(rollout_cost(dyn, cost, step, jnp.asarray(x0), jnp.zeros((steps, 2))))
    rng = np.random.default_rng(0)
    for scale in (1.0, 30.0, 250.0):
        plan = np.clip(scale * rng.standard_normal((steps, 2)), -250, 250).astype(np.float32)
        thrust = float(np.sum(np.linalg.norm(plan, axis=1)))
        j = float(rollout_cost(dyn, cost, step, jnp.asarray(x0), jnp.asarray(plan)))
        assert j - j0 >= margin * thrust - 1e-3 * j0
    # so MPPI's preset, warm-started at zero thrust, keeps (almost) zero thrust: no sampler failure
    config = MPPIConfig(samples=256, horizon=steps, dt=dt, integrator="euler", noise=0.3, temperature=100.0)
    plan, info = mppi_update(dyn, cost, config, dt, jnp.asarray(x0), jnp.zeros((steps, 2)), jax.random.key(0))
    assert float(info.plan_cost) <= j0 * (1 + 1e-6) and float(jnp.max(jnp.abs(plan))) < 1.0


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_shooting_mpc_reaches_the_goal_when_the_obstacles_are_ignored():
    env = gym.make("hjgym/DubinsClutter-v0", terminate_on_collision=False)
    ctrl = default_nominal(env)
    assert isinstance(ctrl, ShootingMPC)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        ctrl.reset(seed)
        collided = False
        for _ in range(600):
            action = ctrl(obs)
            assert env.action_space.contains(action)
            obs, _, terminated, truncated, info = env.step(action)
            collided |= info["collision"]
            if terminated or truncated:
                break
        assert info["is_success"] and collided  # straight through the clutter to the goal


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_default_nominal_by_id_gives_admissible_actions(env_id):
    ctrl = default_nominal(env_id)
    env = gym.make(env_id)
    obs, _ = env.reset(seed=3)
    for _ in range(3):
        a = ctrl(obs)
        assert a.dtype == np.float32 and env.action_space.contains(a)
        obs, *_ = env.step(a)


def test_make_controller_rejects_unknown_names_and_arguments():
    env = gym.make("hjgym/Blimp-v0")
    with pytest.raises(ValueError, match="best_sample"):
        make_controller("lqr", env)
    with pytest.raises(ValueError, match="MPPIConfig fields"):
        make_controller("mppi", env, horizn=10)
    with pytest.raises(ValueError, match="ShootingConfig fields"):
        make_controller("shooting", env, samples=10)
    with pytest.raises(ValueError, match="preset name"):
        make_controller("mppi", env, cost=3)
    best = make_controller("best_sample", env, samples=32)
    assert isinstance(best, MPPI) and best.config.mode == "best"
    rocket = default_nominal("hjgym/RocketLanding-v0")
    assert rocket.hold == 20  # re-plans every 0.01 s at the 0.0005 s control step
