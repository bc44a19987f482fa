"""The episode rules (hjgym.envs.compiled.episode_rules), one function for the Gymnasium cores and the
pure JAX environments: their truth table, and the rocket's liveness cost in both forms."""

from __future__ import annotations

import itertools

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjgym.envs.compiled import episode_rules
from hjgym.envs.functional import make, rollout

FLAGS = list(itertools.product([False, True], repeat=3))  # collision, reached, outside


@pytest.mark.parametrize("terminate_on_collision", [True, False])
@pytest.mark.parametrize("unfinished_is_cost", [False, True])
def test_truth_table_in_numpy_and_jax(terminate_on_collision, unfinished_is_cost):
    collision, reached, outside = (np.array(c) for c in zip(*FLAGS, strict=True))
    n = len(FLAGS)
    rate = np.linspace(-2.0, 1.0, n)
    for steps in (np.full(n, 3), np.full(n, 10)):  # before, at the horizon
        kwargs = dict(dt=0.05, horizon_steps=10, terminate_on_collision=terminate_on_collision,
                      unfinished_is_cost=unfinished_is_cost, violation_penalty=7.0)
        out = episode_rules(np, collision, reached, outside, rate, steps, **kwargs)
        out_jax = episode_rules(jnp, *(jnp.asarray(v) for v in (collision, reached, outside, rate.astype(np.float32),
                                                                steps)), **kwargs)
        success = reached & ~collision
        ended = success | outside | (collision & terminate_on_collision)
        truncated = steps >= 10
        cost = ((ended | truncated) & ~success) if unfinished_is_cost else collision
        expected = {"is_success": success, "terminated": ended, "truncated": truncated, "cost": cost.astype(float),
                    "reward": rate * 0.05 - 7.0 * cost}
        for key, value in expected.items():
            np.testing.assert_array_equal(out[key], value, err_msg=key)
            np.testing.assert_allclose(np.asarray(out_jax[key]), value, rtol=1e-6, atol=1e-6, err_msg=key)
    assert not episode_rules(np, collision, reached, outside, rate, np.full(n, 10**6), **{
        **kwargs, "horizon_steps": None})["truncated"].any()


@pytest.mark.slow  # 8 s on 2 cores: past the fast loop's budget of 3 s a test
def test_the_rocket_costs_one_on_the_step_an_unlanded_episode_ends_in_both_forms():
    """The rocket's constraint is liveness: with no thrust from a start beside the pad, the episode
    ends (it falls out or the horizon truncates it) without landing, and that step -- only that one --
    costs 1, in the Gymnasium env and in its pure JAX form, where a violation penalty is charged."""
    kwargs = {"action_repeat": 20, "violation_penalty": 3.0}  # 10 ms steps, a 1 s horizon
    env = gym.make("hjgym/RocketLanding-v0", **kwargs)
    env.reset(options={"state": (60.0, 80.0, 0.0, 0.0, 0.0, 0.0)})
    zero = np.zeros(env.action_space.shape, np.float32)
    costs, rewards = [], []
    while True:
        _, r, term, trunc, info = env.step(zero)
        costs.append(info["cost"])
        rewards.append(r)
        if term or trunc:
            break
    assert not info["is_success"] and costs[-1] == 1.0 and sum(costs) == 1.0, costs[-3:]
    params = make("hjgym/RocketLanding-v0", **kwargs)
    state = params.reset(jax.random.key(0))[1]
    state = type(state)(jnp.array([60.0, 80.0, 0.0, 0.0, 0.0, 0.0], jnp.float32), state.steps)
    _, (_, _, reward, cost, done, info2) = rollout(params, lambda obs, k: jnp.zeros(zero.shape), jax.random.key(1),
                                                  state, len(costs))
    assert bool(done[-1]) and not bool(done[:-1].any()) and not bool(info2["is_success"].any())
    np.testing.assert_array_equal(np.asarray(cost), np.asarray(costs, np.float32))
    assert float(reward[-1]) == pytest.approx(rewards[-1], rel=1e-5)
    assert rewards[-1] < rewards[-2] - 2.0  # the penalty is charged on that step
