"""SafetyFilterWrapper and VectorSafetyFilterWrapper on a small protocol environment."""

from __future__ import annotations

import math

import equinox as eqx
import gymnasium as gym
import jax
import numpy as np
import pytest

from hjgym.dynamics import Dubins3D
from hjgym.filters import LeastRestrictive, SmoothBlending
from hjgym.problems import get_problem
from hjgym.wrappers import SafetyFilterWrapper, VectorSafetyFilterWrapper


@pytest.fixture(scope="module")
def problem_vf(dubins_vf):
    """The Dubins problem on the tests' 21 x 51 x 31 grid and its value function (the session's,
    conftest.py)."""
    return get_problem("dubins").with_grid(tuple(dubins_vf.grid.shape)), dubins_vf


class DubinsTestEnv(gym.Env):
    """A bare Dubins car in the clutter arena implementing hjgym's FilterableEnv protocol."""

    metadata = {"render_modes": []}

    def __init__(self, problem, vf, dt: float = 0.05):
        self._problem, self._vf = problem, vf
        self.dynamics = problem.dynamics
        self.reach_mode = "safety"
        self.target_function = problem.target
        self.dt = dt
        self.action_space = gym.spaces.Box(-0.75, 0.75, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self._state = np.zeros(3, np.float32)
        self._t = 0.0
        self._step = jax.jit(lambda x, u: x + dt * self.dynamics(x, u))

    @property
    def state(self):
        return self._state.copy()

    @property
    def time(self):
        return self._t

    def value_function(self):
        return self._vf

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if options and "state" in options:
            self._state = np.asarray(options["state"], np.float32)
        else:
            self._state = np.array([1.0, 0.6, self.np_random.uniform(-0.3, 0.3)], np.float32)
        self._t = 0.0
        return self._state.copy(), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action, np.float32))
        self._state = np.asarray(self._step(self._state, np.asarray(action, np.float32)), np.float32)
        self._t += self.dt
        l_value = float(self.target_function(self._state))
        return self._state.copy(), -self.dt, l_value <= 0, False, {"signed_distance": l_value}


def test_info_reports_what_the_filter_did(problem_vf):
    problem, vf = problem_vf
    env = SafetyFilterWrapper(DubinsTestEnv(problem, vf), "least_restrictive", epsilon=0.05, step=None, level=0)
    env.reset(seed=0)
    x = env.unwrapped.state
    obs, reward, terminated, truncated, info = env.step(np.array([0.3], np.float32))
    sf = info["safety_filter"]
    assert set(sf) == {"nominal_action", "action", "value", "intervened", "branch", "fallback", "nominal_clipped",
                       "in_domain", "step", "level", "solve_time_s"}
    assert sf["in_domain"] is True
    assert sf["step"] is None and sf["level"] == 0.0
    assert sf["value"] == pytest.approx(float(vf.value(x)), abs=1e-6)
    assert sf["value"] > 0.05 and not sf["intervened"] and sf["branch"] == "nominal"
    np.testing.assert_array_equal(sf["action"], np.array([0.3], np.float32))
    assert sf["solve_time_s"] > 0 and "signed_distance" in info


@pytest.mark.slow
def test_filter_intervenes_near_an_obstacle_through_a_wrapper_stack(problem_vf):
    problem, vf = problem_vf
    inner = gym.wrappers.TimeLimit(DubinsTestEnv(problem, vf), max_episode_steps=50)
    inner = gym.wrappers.RecordEpisodeStatistics(inner)
    env = SafetyFilterWrapper(inner, "least_restrictive", epsilon=0.05)
    # heading straight at the first circle obstacle, close to it
    cx, cy, r = problem_vf[0].target.parts[0].center.tolist() + [0.0]
    start = np.array([cx, cy - 0.47, 0.0], np.float32)
    assert float(vf.value(start)) <= 0.05
    env.reset(options={"state": start})
    _, _, _, _, info = env.step(np.array([0.0], np.float32))
    sf = info["safety_filter"]
    assert sf["intervened"] and sf["branch"] == "reachability_controller"
    assert abs(float(sf["action"][0])) == pytest.approx(0.75)


def test_bad_actions_raise_clear_errors(problem_vf):
    problem, vf = problem_vf
    env = SafetyFilterWrapper(DubinsTestEnv(problem, vf), "smooth_blending", gamma=2.0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan], np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.array([0.1, 0.2], np.float32))
    with pytest.raises(ValueError, match="outside the action space"):
        env.step(np.array([2.0], np.float32))
    with pytest.raises(ValueError, match="dtype"):
        env.step(np.array(["a"]))
    clipped = SafetyFilterWrapper(DubinsTestEnv(problem, vf), "smooth_blending", gamma=2.0, clip_actions=True)
    clipped.reset(seed=0)
    _, _, _, _, info = clipped.step(np.array([2.0], np.float32))
    assert info["safety_filter"]["nominal_clipped"] and info["safety_filter"]["intervened"]
    assert info["safety_filter"]["nominal_action"][0] == 2.0
    assert abs(info["safety_filter"]["action"][0]) <= 0.75


def test_unknown_filter_and_misplaced_parameters(problem_vf):
    problem, vf = problem_vf
    with pytest.raises(ValueError, match="unknown filter 'blend'.*smooth_blending"):
        SafetyFilterWrapper(DubinsTestEnv(problem, vf), "blend")
    flt = SmoothBlending(problem.dynamics, vf, "safety", gamma=1.0)
    with pytest.raises(ValueError, match="not to a filter object"):
        SafetyFilterWrapper(DubinsTestEnv(problem, vf), flt, gamma=3.0)
    env = SafetyFilterWrapper(DubinsTestEnv(problem, vf), flt)
    env.reset(seed=1)
    env.step(np.array([0.0], np.float32))


class PlainEnv(gym.Env):
    """A user's environment that knows nothing of hjgym: its state is a private attribute."""

    def __init__(self):
        self.action_space = gym.spaces.Box(-0.75, 0.75, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.model = Dubins3D()
        self._x = np.array([1.0, 0.6, 0.0], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x = np.array([1.0, 0.6, 0.0], np.float32)
        return self._x.copy(), {}

    def step(self, action):
        self._x = self._x + 0.05 * np.asarray(self.model(self._x, action), np.float32)
        return self._x.copy(), 0.0, False, False, {}


def test_user_environment_with_state_fn(problem_vf):
    _, vf = problem_vf
    with pytest.raises(ValueError, match="state_fn"):
        SafetyFilterWrapper(PlainEnv(), "smooth_blending", gamma=1.0, dynamics=Dubins3D(), value_function=vf)
    env = SafetyFilterWrapper(PlainEnv(), "smooth_blending", gamma=1.0, dynamics=Dubins3D(), value_function=vf,
                              state_fn=lambda e: e.unwrapped._x)
    env.reset()
    _, _, _, _, info = env.step(np.array([0.1], np.float32))
    assert info["safety_filter"]["value"] == pytest.approx(float(vf.value(np.array([1.0, 0.6, 0.0]))), abs=1e-6)


@pytest.mark.slow  # 3 s on 2 cores: past the fast loop's budget of 3 s a test
def test_vector_wrapper_matches_single_decisions(problem_vf):
    problem, vf = problem_vf
    n = 4
    vec = gym.vector.SyncVectorEnv([lambda: DubinsTestEnv(problem, vf) for _ in range(n)])
    venv = VectorSafetyFilterWrapper(vec, "smooth_blending", gamma=2.0)
    rng = np.random.default_rng(0)
    starts = np.column_stack([rng.uniform(0.3, 1.7, n), rng.uniform(0.4, 1.6, n),
                              rng.uniform(-math.pi, math.pi, n)]).astype(np.float32)
    venv.reset(seed=0)
    for i, e in enumerate(vec.envs):
        e.reset(options={"state": starts[i]})
    actions = rng.uniform(-0.75, 0.75, (n, 1)).astype(np.float32)
    _, _, _, _, infos = venv.step(actions)
    sf = infos["safety_filter"]
    assert sf["action"].shape == (n, 1) and sf["value"].shape == (n,)
    for i in range(n):
        single = SafetyFilterWrapper(DubinsTestEnv(problem, vf), "smooth_blending", gamma=2.0)
        single.reset(options={"state": starts[i]})
        _, _, _, _, info = single.step(actions[i])
        np.testing.assert_allclose(sf["action"][i], info["safety_filter"]["action"], atol=1e-6)
        assert sf["value"][i] == pytest.approx(info["safety_filter"]["value"], abs=1e-6)
    with pytest.raises(ValueError, match="shape"):
        venv.step(actions[:2])


def test_filtered_episode_stays_safe_where_the_nominal_collides(problem_vf):
    problem, vf = problem_vf
    start = np.array([0.65, 1.0, 0.0], np.float32)  # below the first circle, heading at it

    def run(env):
        env.reset(options={"state": start})
        for _ in range(100):
            _, _, terminated, _, _ = env.step(np.array([0.0], np.float32))
            if terminated:
                return True
        return False

    assert run(DubinsTestEnv(problem, vf)), "driving straight ahead should hit the obstacle"
    assert not run(SafetyFilterWrapper(DubinsTestEnv(problem, vf), "smooth_blending", gamma=2.0, epsilon=0.05))


@pytest.mark.slow
def test_sampled_data_step_from_the_environment(problem_vf):
    """step="env" builds the sampled-data filter at the environment's control step (single and
    vector); a bad step, or "env" on an environment without ``dt``, is a clear error."""
    problem, vf = problem_vf
    env = SafetyFilterWrapper(DubinsTestEnv(problem, vf, dt=0.05), "least_restrictive", epsilon=0.05, step="env")
    assert float(env.filter.step) == pytest.approx(0.05)
    short = SafetyFilterWrapper(DubinsTestEnv(problem, vf), "sb", gamma=2.0, step=0.01, level=0)
    assert float(short.filter.step) == pytest.approx(0.01)
    assert SafetyFilterWrapper(DubinsTestEnv(problem, vf), "sb", gamma=2.0, step=None).filter.step is None
    vec = gym.vector.SyncVectorEnv([lambda: DubinsTestEnv(problem, vf, dt=0.02) for _ in range(2)])
    vec_wrapper = VectorSafetyFilterWrapper(vec, "sb", gamma=2.0, step="env", level=0)
    assert float(vec_wrapper.filter.step) == pytest.approx(0.02)
    with pytest.raises(ValueError, match="step must be None, a number of seconds, 'env' or 'auto'; got 'every'"):
        SafetyFilterWrapper(DubinsTestEnv(problem, vf), "sb", gamma=2.0, step="every")
    # without a dt, the default is continuous time (and level 0): reported, not an error
    plain = SafetyFilterWrapper(PlainEnv(), "sb", gamma=1.0, dynamics=Dubins3D(), value_function=vf,
                                state_fn=lambda e: e.unwrapped._x)
    assert plain.filter.step is None and float(plain.filter.level) == 0.0 and plain.safe_level is None
    with pytest.raises(ValueError, match="control step must be a positive"):
        SafetyFilterWrapper(DubinsTestEnv(problem, vf), "sb", gamma=2.0, step=-0.05)
    with pytest.raises(ValueError, match="needs an environment with a control step"):
        SafetyFilterWrapper(PlainEnv(), "sb", gamma=1.0, dynamics=Dubins3D(), value_function=vf,
                            state_fn=lambda e: e.unwrapped._x, step="env")
    # the sampled-data decision is the filter's own (same action as calling it directly)
    env.reset(options={"state": np.array([1.0, 0.6, 0.0], np.float32)})
    _, _, _, _, info = env.step(np.array([0.3], np.float32))
    u, _ = LeastRestrictive(problem.dynamics, vf, "safety", epsilon=0.05, step=0.05)(
        np.array([1.0, 0.6, 0.0], np.float32), np.array([0.3], np.float32))
    np.testing.assert_allclose(info["safety_filter"]["action"], np.asarray(u), atol=1e-7)


@pytest.mark.slow
def test_wrappers_share_one_compilation_and_keep_their_own_parameters(problem_vf):
    """Wrappers whose filters differ only in arrays (gamma) share the jitted decision; each still
    decides with its own gamma; so do filters that differ only in their control step."""
    from hjgym import _jit

    problem, vf = problem_vf
    rng = np.random.default_rng(0)
    xs = np.column_stack([rng.uniform(0.2, 1.8, 2000), rng.uniform(0.2, 5.4, 2000),
                          rng.uniform(-math.pi, math.pi, 2000)]).astype(np.float32)
    nominal = np.array([0.75], np.float32)
    u_lo, _ = SmoothBlending(problem.dynamics, vf, "safety", gamma=0.2)(xs, np.tile(nominal, (2000, 1)))
    u_hi, _ = SmoothBlending(problem.dynamics, vf, "safety", gamma=50.0)(xs, np.tile(nominal, (2000, 1)))
    state = xs[np.argmax(np.abs(np.asarray(u_lo) - np.asarray(u_hi))[:, 0])]  # where the gammas differ
    wrappers = [SafetyFilterWrapper(DubinsTestEnv(problem, vf), "sb", gamma=g, step=None, level=0) for g in (0.2, 50.0)]
    statics = [eqx.partition(w.filter, eqx.is_array)[1] for w in wrappers]
    assert statics[0] == statics[1] and _jit._COMPILED.get(("filter", statics[0])) is not None
    actions = []
    for w, g in zip(wrappers, (0.2, 50.0), strict=True):
        w.reset(options={"state": state})
        _, _, _, _, info = w.step(nominal)
        direct, _ = SmoothBlending(problem.dynamics, vf, "safety", gamma=g)(state, nominal)
        np.testing.assert_allclose(info["safety_filter"]["action"], np.asarray(direct), atol=1e-7)
        actions.append(info["safety_filter"]["action"])
    assert abs(float(actions[0][0]) - float(actions[1][0])) > 1e-3  # the gammas did matter here
    # the step is data too: held steps of 0.05 s and 0.2 s share one function (the continuous
    # filter, step=None, is another structure) and each predicts with its own step
    stepped = [SafetyFilterWrapper(DubinsTestEnv(problem, vf, dt=h), "sb", gamma=0.2, step=h, level=0)
               for h in (0.05, 0.2)]
    assert all(eqx.partition(w.filter, eqx.is_array)[1] == statics[0] for w in stepped)
    u_short, _ = SmoothBlending(problem.dynamics, vf, "safety", gamma=0.2, step=0.05)(xs, np.tile(nominal, (2000, 1)))
    u_long, _ = SmoothBlending(problem.dynamics, vf, "safety", gamma=0.2, step=0.2)(xs, np.tile(nominal, (2000, 1)))
    state = xs[np.argmax(np.abs(np.asarray(u_short) - np.asarray(u_long))[:, 0])]  # where the steps differ
    decide = _jit._COMPILED[("filter", statics[0])]
    held, compiled = [], []
    for w, h in zip(stepped, (0.05, 0.2), strict=True):
        w.reset(options={"state": state})
        _, _, _, _, info = w.step(nominal)
        compiled.append(decide._cache_size())
        direct, _ = SmoothBlending(problem.dynamics, vf, "safety", gamma=0.2, step=h)(state, nominal)
        np.testing.assert_allclose(info["safety_filter"]["action"], np.asarray(direct), atol=1e-7)
        assert info["safety_filter"]["step"] == pytest.approx(h)
        held.append(float(info["safety_filter"]["action"][0]))
    assert abs(held[0] - held[1]) > 1e-4  # the steps did matter here
    assert compiled[1] == compiled[0]  # the second step compiled nothing new


@pytest.mark.slow  # 8 s on 2 cores: past the fast loop's budget of 3 s a test
def test_defaults_are_sampled_data_at_the_safe_level(problem_vf, tmp_path, monkeypatch):
    """With no argument but the filter's name, a wrapper filters at the environment's control step
    and at the safe level of hjgym.filters.level (computed once, then read from the cache);
    info reports both; step=None gives the paper's continuous-time filter at level 0."""
    from hjgym.filters.level import cached_safe_level

    monkeypatch.setenv("HJGYM_CACHE_DIR", str(tmp_path))
    problem, vf = problem_vf
    env = SafetyFilterWrapper(DubinsTestEnv(problem, vf), "least_restrictive")
    expected = cached_safe_level(problem.dynamics, vf, problem.target, 0.05, tmp_path)
    assert len(list(tmp_path.glob("safe-level-*.json"))) == 1  # the wrapper wrote it; this call read it
    assert float(env.filter.step) == pytest.approx(0.05) and expected.level is not None and expected.level > 0
    assert float(env.filter.level) == pytest.approx(expected.level) and env.safe_level == expected
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0], np.float32))
    assert info["safety_filter"]["step"] == pytest.approx(0.05)
    assert info["safety_filter"]["level"] == pytest.approx(expected.level)
    vec = gym.vector.SyncVectorEnv([lambda: DubinsTestEnv(problem, vf) for _ in range(2)])
    venv = VectorSafetyFilterWrapper(vec, "sb", gamma=2.0)
    assert float(venv.filter.level) == pytest.approx(expected.level) and float(venv.filter.step) == pytest.approx(0.05)
    paper = SafetyFilterWrapper(DubinsTestEnv(problem, vf), "least_restrictive", step=None)
    assert paper.filter.step is None and float(paper.filter.level) == 0.0
    with pytest.raises(ValueError, match="filter 'reach' has no level"):
        SafetyFilterWrapper(DubinsTestEnv(problem, vf), "reach", level=0.1)
    with pytest.raises(ValueError, match="level must be >= 0; got -0.1"):
        SafetyFilterWrapper(DubinsTestEnv(problem, vf), "lr", level=-0.1)


@pytest.mark.slow
def test_sampled_data_filter_on_the_rocket_network():
    """The sampled-data filter through the wrapper on a neural value function (the shipped rocket
    network, whose domain bounds are arrays of the jitted pytree): it runs and agrees with the
    filter called directly."""
    env = SafetyFilterWrapper(gym.make("hjgym/RocketLanding-v0", action_repeat=200), "least_restrictive", step="env")
    assert float(env.filter.step) == pytest.approx(0.1)
    env.reset(seed=0)
    x = np.asarray(env.unwrapped.state, np.float32)
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    u, _ = env.filter(x, np.zeros(2, np.float32), 0.0)
    np.testing.assert_allclose(info["safety_filter"]["action"], np.asarray(u), atol=1e-5)
    assert np.all(np.abs(info["safety_filter"]["action"]) <= 250.0)


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
def test_info_says_when_the_state_leaves_the_value_functions_domain():
    """The rocket's network is trained on vy, vz in [-200, 200]; a state beyond that is filtered with
    an untrained V, and info says so (single and vector wrappers)."""
    env = SafetyFilterWrapper(gym.make("hjgym/RocketLanding-v0"), "least_restrictive", step=None)
    env.reset(options={"state": [60.0, 70.0, 0.0, 0.0, 0.0, 0.0]})
    assert env.step(np.zeros(2, np.float32))[4]["safety_filter"]["in_domain"] is True
    env.reset(options={"state": [60.0, 70.0, 0.0, 0.0, -199.9, 0.0]})  # falling out of the box in one step
    info = env.step(np.zeros(2, np.float32))[4]["safety_filter"]
    env.reset(options={"state": [60.0, 70.0, 0.0, 300.0, 0.0, 0.0]})  # vy = 300: beyond the trained 200
    assert env.step(np.zeros(2, np.float32))[4]["safety_filter"]["in_domain"] is False
    assert isinstance(info["in_domain"], bool)
    from hjgym.envs import RocketLandingVectorEnv

    venv = VectorSafetyFilterWrapper(RocketLandingVectorEnv(num_envs=2), "least_restrictive", step=None)
    venv.reset(options={"state": np.array([[60.0, 70.0, 0, 0, 0, 0], [60.0, 70.0, 0, 300.0, 0, 0]], np.float32)})
    inside = venv.step(np.zeros((2, 2), np.float32))[4]["safety_filter"]["in_domain"]
    assert inside.tolist() == [True, False]
