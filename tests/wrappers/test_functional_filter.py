"""The filter inside the pure JAX environment (hjgym.wrappers.functional) against the filter wrappers."""

from __future__ import annotations

import functools
import math

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjgym.envs.functional import EnvState, first_episode, step
from hjgym.filters import BRANCHES
from hjgym.problems import DUBINS_LAYOUT
from hjgym.wrappers import VectorSafetyFilterWrapper
from hjgym.wrappers.functional import make_filtered

ENV = "hjgym/DubinsClutter-v0"


def _towards_goal(obs):
    """Turn as fast as allowed towards the goal, ignoring the obstacles (phi from the y axis)."""
    gx, gy = DUBINS_LAYOUT.goal
    want = jnp.arctan2(gx - obs[..., 0], gy - obs[..., 1])
    err = jnp.mod(want - obs[..., 2] + math.pi, 2 * math.pi) - math.pi
    return jnp.clip(3.0 * err, -0.75, 0.75)[..., None]


@pytest.mark.slow  # a compiled filter per case; the fast loop checks the step's report below
@pytest.mark.parametrize("name, params", [
    ("least_restrictive", {}),
    ("smooth_least_restrictive", {}),
    ("smooth_blending", {"gamma": 4.0}),
], ids=["lr", "slr", "sb4"])
def test_decisions_are_the_vector_wrapper_s(name, params, dubins_vf):
    """At the defaults of both (sampled-data at dt, the safe level), on the states of a filtered run
    under random actions: the same applied actions and the same branches."""
    n = 48
    env = make_filtered(ENV, name, value_function=dubins_vf, **params)
    venv = gym.make_vec(ENV, num_envs=n, vectorization_mode="vector_entry_point", value_function=dubins_vf,
                        autoreset_mode="Disabled")
    wrapped = VectorSafetyFilterWrapper(venv, name, **params)
    assert float(env.filter.level) == pytest.approx(wrapped.safe_level.level)
    assert float(env.filter.control_step) == pytest.approx(venv.unwrapped.dt)
    wrapped.reset(seed=4)
    decide = jax.jit(jax.vmap(env.decide))
    rng = np.random.default_rng(4)
    intervened, worst, differ = 0, 0.0, 0
    for _ in range(80):
        a = rng.uniform(-0.75, 0.75, (n, 1)).astype(np.float32)
        core = venv.unwrapped.core
        u, info = decide(EnvState(jnp.asarray(core.states), jnp.asarray(venv.unwrapped._steps, jnp.int32)),
                         jnp.asarray(a))
        *_, infos = wrapped.step(a)
        report = infos["safety_filter"]
        same = np.array([BRANCHES[int(b)] for b in np.asarray(info.branch)]) == report["branch"]
        differ += int((~same).sum())
        worst = max(worst, float(np.max(np.abs(np.asarray(u) - report["action"])[same], initial=0.0)))
        intervened += int(report["intervened"].sum())
    assert intervened > n  # the filter did act
    # two compiled programs: a state within float32 rounding of a switching threshold may go either
    # way (none did on the CPUs tried); a real difference would show in many of the 3,840 decisions
    assert differ <= 2, differ
    assert worst <= 1e-6 * 0.75, worst  # float32 rounding of the action's scale


@pytest.mark.slow  # two 400-step programs per filter (~15 s); the fast loop checks the decisions above
@pytest.mark.parametrize("name", ["least_restrictive", "smooth_blending"], ids=["lr", "sb"])
def test_a_jitted_batch_of_filtered_greedy_episodes_never_collides(name, dubins_vf_medium):
    """256 episodes of the greedy nominal (which alone collides in most of them) in one compiled
    program, at the wrapper's defaults: no step touches an obstacle or a wall."""
    env = make_filtered(ENV, name, value_function=dubins_vf_medium)
    bare = env.env

    def policy(obs, key):
        return _towards_goal(obs)

    @functools.partial(jax.jit, static_argnums=1)
    def episodes(key, filtered):
        one = functools.partial(first_episode, env if filtered else bare, policy, steps=400)
        return jax.vmap(one)(jax.random.split(key, 256))

    run = {k: np.asarray(v) for k, v in episodes(jax.random.key(0), True).items()}
    assert run["collided"].sum() == 0 and run["clearance"].min() > 0.0, (run["collided"].sum(), run["clearance"].min())
    assert run["reached"].mean() > 0.5, run["reached"].mean()  # safety is not bought by never arriving
    assert np.asarray(episodes(jax.random.key(0), False)["collided"]).mean() > 0.5  # the nominal alone does collide


@pytest.mark.slow  # 8,192 episodes x 600 steps per filter (~15 s)
@pytest.mark.parametrize("name", ["least_restrictive", "smooth_least_restrictive"], ids=["lr", "slr"])
def test_random_episodes_never_collide_on_a_coarse_grid(name, dubins_vf):
    """The tests' 21 x 51 x 31 grid is coarse (the 6 cm channel between the second disk and the wall
    is narrower than a cell). A level checked over fixed 3 s fallback rollouts (0.0597 here) let LR
    and SLR collide in 27 and 50 of 32,768 episodes of this random nominal: pi* ran 7 s along the
    level into the channel (bench/RESULTS.md, "The safe level's horizon"; about 7 and 12 expected
    collisions in 8,192). The level of 10 s rollouts (0.0976) leaves none."""
    env = make_filtered(ENV, name, value_function=dubins_vf)
    lo, hi = env.env.action_low, env.env.action_high

    def policy(obs, key):  # what early PPO proposes: N(0, 1) clipped to the action box
        return jnp.clip(jax.random.normal(key, lo.shape), lo, hi)

    @jax.jit
    def episodes(env, key):
        return jax.vmap(lambda k: first_episode(env, policy, k, 600))(jax.random.split(key, 8192))

    run = episodes(env, jax.random.key(0))
    collided, clearance = np.asarray(run["collided"]), np.asarray(run["clearance"])
    assert collided.sum() == 0 and clearance.min() > 0.0, (collided.sum(), clearance.min(), env.filter.level)


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
def test_the_step_reports_what_the_filter_did(dubins_vf):
    env = make_filtered(ENV, "least_restrictive", value_function=dubins_vf)
    # heading straight at the first disk's edge, close: the filter must take over
    state = EnvState(jnp.array([0.65, 1.3, 0.0], jnp.float32), jnp.zeros((), jnp.int32))
    obs, new, reward, cost, done, info = jax.jit(step)(jax.random.key(0), state, jnp.array([0.0]), env)
    report = info["safety_filter"]
    assert bool(report["intervened"]) and BRANCHES[int(report["branch"])] == "reachability_controller"
    assert float(report["nominal_action"][0]) == 0.0 and abs(float(report["action"][0])) == pytest.approx(0.75)
    assert float(report["level"]) == pytest.approx(float(env.filter.level)) and not bool(report["nominal_clipped"])


def test_an_env_without_a_pure_jax_form_is_refused_before_any_solve():
    with pytest.raises(NotImplementedError, match="pymunk"):
        make_filtered("hjgym/DubinsClutterPhysics-v0", "least_restrictive")
