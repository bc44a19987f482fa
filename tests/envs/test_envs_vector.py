"""Native vector environments (``vector_entry_point``) against N single environments, autoreset
semantics, the vector filter wrapper and a short stable-baselines3 run."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import hjgym
from hjgym.envs import ENVIRONMENTS
from hjgym.wrappers import SafetyFilterWrapper, VectorSafetyFilterWrapper

EPS32 = float(np.finfo(np.float32).eps)

# short horizons, so that every sub-environment truncates (and autoresets) within the rollout
CASES = [("hjgym/DubinsClutter-v0", {"horizon": 0.5}),
         ("hjgym/DubinsClutterPhysics-v0", {"horizon": 0.5, "sensor_noise": 0.02}),
         ("hjgym/Blimp-v0", {"horizon": 0.5, "disturbance": "random"}),
         ("hjgym/RocketLanding-v0", {"horizon": 0.1, "action_repeat": 20})]


def assert_same_infos(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for key in a:
        if isinstance(a[key], dict):
            assert_same_infos(a[key], b[key])
        elif a[key].dtype == object:
            for x, y in zip(a[key], b[key], strict=True):
                assert (x is None and y is None) or np.allclose(x, y, atol=1e-5)
        elif a[key].dtype == bool:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            np.testing.assert_allclose(a[key], b[key], rtol=32 * EPS32, atol=1e-5, err_msg=key)


def rollouts(env_id, kwargs, mode, steps=25, n=3):
    native = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kwargs)
    sync = gym.make_vec(env_id, num_envs=n, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode},
                        **kwargs)
    assert native.metadata["autoreset_mode"] == mode == sync.metadata["autoreset_mode"]
    rng = np.random.default_rng(0)
    space = native.single_action_space
    out = []
    for env in (native, sync):
        obs, info = env.reset(seed=11)
        trace = [(obs, info)]
        actions = rng.uniform(space.low, space.high, (steps, n, *space.shape)).astype(np.float32)
        rng = np.random.default_rng(0)
        for a in actions:
            trace.append(env.step(a))
        out.append(trace)
    return native, out


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("env_id,kwargs", CASES)
def test_native_vector_env_matches_single_envs(env_id, kwargs, mode):
    native, (mine, theirs) = rollouts(env_id, kwargs, mode)
    assert isinstance(native.unwrapped, gym.vector.VectorEnv) and not hasattr(native.unwrapped, "envs")
    ends = 0
    for k, (a, b) in enumerate(zip(mine, theirs, strict=True)):
        # the batched and the one-row programs may round differently: 32 float32 ulps of the value
        # (the rocket's observations are ~100), 1e-5 absolute near zero
        np.testing.assert_allclose(a[0], b[0], rtol=32 * EPS32, atol=1e-5, err_msg=f"observations at step {k}")
        assert a[0].dtype == b[0].dtype == np.float32
        if k:
            np.testing.assert_allclose(a[1], b[1], rtol=32 * EPS32, atol=1e-5, err_msg=f"rewards at step {k}")
            np.testing.assert_array_equal(a[2], b[2])
            np.testing.assert_array_equal(a[3], b[3])
            ends += int(np.sum(a[2] | a[3]))
        assert_same_infos(a[-1], b[-1])
    assert ends >= 3, "every sub-environment should have ended (and been reset) at least once"


def test_next_step_autoreset_and_protocol_attributes():
    env = gym.make_vec("hjgym/DubinsClutter-v0", num_envs=2, vectorization_mode="vector_entry_point", horizon=0.1)
    base = env.unwrapped
    starts = np.array([[1.0, 0.6, 0.0], [0.5, 0.8, 4.0]], np.float32)
    obs, info = env.reset(seed=0, options={"state": starts})
    np.testing.assert_allclose(obs[1], [0.5, 0.8, 4.0 - 2 * np.pi], atol=1e-6)
    np.testing.assert_array_equal(base.states, obs)
    assert base.dynamics is base.core.dynamics and base.reach_mode == "safety" and base.target_function is not None
    a = np.zeros((2, 1), np.float32)
    env.step(a)
    _, rewards, terminated, truncated, _ = env.step(a)
    assert truncated.all() and not terminated.any() and np.allclose(base.times, 0.1)
    obs, rewards, terminated, truncated, info = env.step(a)  # the autoreset step: action ignored
    assert np.all(rewards == 0) and not (terminated | truncated).any() and np.all(base.times == 0)
    assert np.all(np.abs(obs[:, 1] - 0.6) <= 0.1), "fresh starts from the documented distribution"
    obs, _ = env.reset(options={"state": starts, "reset_mask": np.array([True, False])})
    np.testing.assert_allclose(obs[0], starts[0], atol=1e-6)
    with pytest.raises(ValueError, match="outside the action space"):
        env.step(np.full((2, 1), 5.0, np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 1), np.float32))
    frames = gym.make_vec("hjgym/Blimp-v0", num_envs=2, vectorization_mode="vector_entry_point",
                          render_mode="rgb_array")
    frames.reset(seed=0)
    frames.step(np.zeros((2, 2), np.float32))
    pictures = frames.render()
    assert len(pictures) == 2 and pictures[0].shape == pictures[1].shape and pictures[0].ndim == 3


def test_both_shells_read_the_filter_protocol_from_one_core_shell():
    from hjgym.envs.shell import CoreShell
    from hjgym.envs.single import HJEnv
    from hjgym.envs.vector import HJVectorEnv
    from hjgym.wrappers import resolve_source

    for cls in (HJEnv, HJVectorEnv):
        for name in ("dynamics", "reach_mode", "target_function", "value_function"):
            assert getattr(cls, name) is getattr(CoreShell, name), f"{cls.__name__}.{name} is written again"
    marker = object()
    single = gym.make("hjgym/Blimp-v0", value_function=marker)
    vector = gym.make_vec("hjgym/Blimp-v0", num_envs=2, vectorization_mode="vector_entry_point",
                          value_function=marker)
    for env in (single.unwrapped, vector.unwrapped):
        core = env.core
        assert env.dynamics is core.dynamics and env.target_function is core.target_function
        assert env.reach_mode == core.reach_mode == "safety" and env.value_function() is marker
    source = resolve_source(single)
    assert source.dynamics is single.unwrapped.core.dynamics and source.value_function is marker
    assert source.mode == "safety" and source.target is single.unwrapped.core.target_function
    wrapped = VectorSafetyFilterWrapper(vector, "none")
    assert wrapped.source.dynamics is vector.unwrapped.core.dynamics and wrapped.source.mode == "safety"
    for make in (hjgym.envs.BlimpEnv, lambda **kw: hjgym.envs.BlimpVectorEnv(num_envs=2, **kw)):
        with pytest.raises(ValueError, match="render_mode 'bogus'"):
            make(render_mode="bogus")


@pytest.mark.slow
def test_vector_filter_wrapper_on_the_native_env(dubins_vf):
    n = 4
    native = gym.make_vec("hjgym/DubinsClutter-v0", num_envs=n, vectorization_mode="vector_entry_point",
                          value_function=dubins_vf)
    venv = VectorSafetyFilterWrapper(native, "smooth_blending", gamma=2.0)
    venv.reset(seed=5)
    rng = np.random.default_rng(1)
    states = native.unwrapped.states
    actions = rng.uniform(-0.75, 0.75, (n, 1)).astype(np.float32)
    _, _, _, _, infos = venv.step(actions)
    sf = infos["safety_filter"]
    assert sf["action"].shape == (n, 1) and sf["value"].shape == (n,)
    single = SafetyFilterWrapper(gym.make("hjgym/DubinsClutter-v0", value_function=dubins_vf),
                                 "smooth_blending", gamma=2.0)  # one wrapper (one compilation) for every row
    for i in range(n):
        single.reset(options={"state": states[i]})
        _, _, _, _, info = single.step(actions[i])
        np.testing.assert_allclose(sf["action"][i], info["safety_filter"]["action"], atol=1e-5)
        np.testing.assert_allclose(native.unwrapped.states[i], single.unwrapped.state, atol=1e-5)


@pytest.mark.slow
def test_stable_baselines3_trains_under_the_filter(dubins_vf):
    from stable_baselines3 import PPO

    env = SafetyFilterWrapper(gym.make("hjgym/DubinsClutter-v0", value_function=dubins_vf, horizon=2.0),
                              "least_restrictive", epsilon=0.05)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert action.shape == env.action_space.shape and np.all(np.isfinite(action))
    # SB3 clips a Box policy's action itself before env.step; the filter then acts on it
    _, _, _, _, info = env.step(np.clip(action, env.action_space.low, env.action_space.high))
    applied = info["safety_filter"]["action"]
    assert np.all(applied >= env.action_space.low) and np.all(applied <= env.action_space.high)
    assert info["safety_filter"]["step"] == pytest.approx(env.unwrapped.dt)  # the default: sampled-data


def test_every_id_has_a_native_vector_env():
    for env_id in ENVIRONMENTS:
        env = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
        obs, _ = env.reset(seed=0)
        assert obs.shape == (2, *env.single_observation_space.shape)
        assert env.observation_space.contains(obs)
        env.close()


def test_a_transposed_batch_of_actions_is_an_error_not_a_reshape():
    """3 blimps take a (3, 2) batch; its transpose (2, 3) has the same size and was reshaped, mixing
    up the blimps' controls. Singleton axes still may differ (a (1, m) action for one env)."""
    from hjgym.envs import BlimpVectorEnv

    venv = BlimpVectorEnv(num_envs=3)
    venv.reset(seed=0)
    actions = np.array([[0.5, 1.0], [0.0, -1.0], [-0.5, 0.0]], np.float32)
    with pytest.raises(ValueError, match=r"has shape \(2, 3\); expected \(3, 2\)"):
        venv.step(actions.T)
    venv.step(actions)
    single = gym.make("hjgym/DubinsClutter-v0")
    single.reset(seed=0)
    single.step(np.array([[0.3]], np.float32))  # (1, 1) for (1,): the same action
    with pytest.raises(ValueError, match="has shape"):
        single.step(np.zeros(2, np.float32))
