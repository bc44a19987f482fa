"""hjgym's environments: conformance (Gymnasium and SB3 checkers, bare and filtered), the
integrator against the Dynamics object, pymunk against l(x), episode ends, info, rendering."""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest
from _env_checks import checked, rk4_reference
from gymnasium.utils.env_checker import check_env

from hjgym.envs import ENVIRONMENTS
from hjgym.reach import ValueFunction
from hjgym.wrappers import FilterableEnv, SafetyFilterWrapper

matplotlib.use("Agg")
IDS = list(ENVIRONMENTS)
DUBINS_IDS = ["hjgym/DubinsClutter-v0", "hjgym/DubinsClutterPhysics-v0"]


#: the session fixture (conftest.py) of each environment's small value function; the rocket has none
SMALL_VF = {"hjgym/DubinsClutter-v0": "dubins_vf", "hjgym/DubinsClutterPhysics-v0": "dubins_physics_vf",
            "hjgym/DubinsMovingObstacles-v0": "dubins_moving_vf",
            "hjgym/Blimp-v0": "blimp_vf", "hjgym/BlimpWalls-v0": "blimp_walls_vf", "hjgym/RocketLanding-v0": None}


def small_vf(env_id, request, physics_own=True):
    """The small value function of ``env_id``, solved (or loaded) only when a test asks for it:
    a test parametrized over the environments does not solve every environment's for each one.
    ``physics_own=False`` gives the physics twin the kinematic car's (its render needs any)."""
    name = SMALL_VF[env_id]
    if name == "dubins_physics_vf" and not physics_own:
        name = "dubins_vf"
    return None if name is None else request.getfixturevalue(name)


class RocketStandIn(ValueFunction):
    """An analytic stand-in for the rocket's (not yet learned) V(x, t): l(x) - 120 (1 - t)."""

    def _value(self, x, t):
        return jnp.max(jnp.stack([jnp.abs(x[0]) - 20, x[1] - 20, -x[1]])) - 120.0 * (1.0 - t)

    @property
    def state_dim(self):
        return 6





@pytest.mark.slow  # 9 s on 2 cores: past the fast loop's budget of 3 s a test
def test_import_registers_ids_without_loading_jax_or_pymunk():
    code = ("import sys, hjgym, gymnasium as gym; "
            f"assert all(i in gym.registry for i in {IDS!r}), 'not registered'; "
            "assert 'jax' not in sys.modules and 'pymunk' not in sys.modules, 'heavy import'")
    subprocess.run([sys.executable, "-c", code], check=True)
    for env_id in IDS:
        assert gym.spec(env_id).vector_entry_point is not None
    # every layer is an attribute of the package, loaded on first access; the filters need no QP solver
    code = ("import sys, hjgym; assert 'jax' not in sys.modules; "
            "assert callable(hjgym.filters.make_filter) and hjgym.wrappers.SafetyFilterWrapper and hjgym.metrics; "
            "assert 'qpsolvers' not in sys.modules and 'scipy' not in sys.modules, 'the filters loaded a QP stack'")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.slow  # a process that builds an environment: 6 s
def test_gym_make_without_importing_hjgym_first():
    """Gymnasium's module-prefixed id works without ``import hjgym`` (the README says so)."""
    code = "import gymnasium as gym; env = gym.make('hjgym:hjgym/DubinsClutter-v0'); print(env.action_space.shape)"
    assert subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip() \
        == "(1,)"


@pytest.mark.slow  # 17 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("env_id", IDS)
def test_checkers_on_the_bare_environment(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id)
    checked(check_env, env.unwrapped)  # incl. both render modes, through env.spec
    checked(sb3_check_env, gym.make(env_id).unwrapped)
    assert env.unwrapped.core.cached_value_function is None, "a checker must not trigger a value-function solve"


@pytest.mark.slow
@pytest.mark.parametrize("env_id", IDS)
def test_checkers_under_the_filter_wrapper(env_id, request):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    # the physics twin gets its own value function (solved with its velocity error as a disturbance)
    vf = small_vf(env_id, request)
    # the rocket has no value function yet: "none" needs none ("cbf" is safety-only)
    flt = dict(filter="none") if vf is None else dict(filter="smooth_blending", gamma=2.0)
    if env_id == "hjgym/BlimpWalls-v0":  # its 21 x 21 x 11 x 9 grid has no safe level (test_envs_blimp_walls.py)
        flt["level"] = 0
    if env_id == "hjgym/DubinsMovingObstacles-v0":  # reach-avoid: a margin of its own, not the level's (slow)
        flt.update(level=0, epsilon=-0.1)
    kwargs = {} if vf is None else {"value_function": vf}
    # report_time=False: the checker compares the infos of two identical steps exactly
    checked(check_env, SafetyFilterWrapper(gym.make(env_id, **kwargs), report_time=False, **flt))
    checked(sb3_check_env, SafetyFilterWrapper(gym.make(env_id, **kwargs), **flt))


@pytest.mark.slow
def test_model_mismatch_eats_the_epsilon_margin(dubins_vf):
    """The paper's hardware lesson: switching at V = 0 collides in discrete time, epsilon = 0.05
    keeps the robot clear, and the rigid-body robot uses up more of that margin."""
    def episode(env_id, epsilon):
        env = SafetyFilterWrapper(gym.make(env_id, value_function=dubins_vf), "least_restrictive", epsilon=epsilon,
                                  step=None, level=0)  # the paper's continuous-time LR
        env.reset(seed=0)
        clearance = np.inf
        for _ in range(600):  # nominal: turn towards the goal, ignoring the obstacles
            x = env.unwrapped.state
            error = math.remainder(math.atan2(1.0 - x[0], 5.0 - x[1]) - x[2], 2 * math.pi)
            _, _, terminated, truncated, info = env.step(np.array([np.clip(2 * error, -0.75, 0.75)], np.float32))
            clearance = min(clearance, info["signed_distance"])
            if terminated or truncated:
                return info["collision"], info["is_success"], clearance
        return False, False, clearance

    kinematic, physics = episode(DUBINS_IDS[0], 0.05), episode(DUBINS_IDS[1], 0.05)
    assert kinematic[:2] == physics[:2] == (False, True)
    assert 0 < physics[2] < kinematic[2]
    assert episode(DUBINS_IDS[1], 0.0)[0], "switching exactly at V = 0 should collide"


def test_filter_reads_the_model_state_and_time(dubins_vf):
    """The filter sees the true state in its model's coordinates (model_state: the physics twin's
    effective heading), never the noisy observation."""
    assert isinstance(gym.make(DUBINS_IDS[1]).unwrapped, FilterableEnv)
    env = SafetyFilterWrapper(gym.make("hjgym/DubinsClutterPhysics-v0", value_function=dubins_vf, sensor_noise=0.05),
                              filter="least_restrictive", epsilon=0.05, step=None, level=0)
    obs, _ = env.reset(seed=3)
    x = env.unwrapped.state
    assert not np.allclose(obs, x) and np.allclose(obs, x, atol=0.3)
    for _ in range(3):
        x = env.unwrapped.model_state
        _, _, _, _, info = env.step(np.array([0.7], np.float32))
        assert info["safety_filter"]["value"] == pytest.approx(float(dubins_vf.value(x)), abs=1e-6)
    assert abs(env.unwrapped.model_state[2] - env.unwrapped.state[2]) > 0.01, "the turn in the actuator counts"
    assert env.unwrapped.time == pytest.approx(0.15)


@pytest.mark.parametrize("env_id,kwargs", [("hjgym/DubinsClutter-v0", {}),
                                           ("hjgym/DubinsClutterPhysics-v0", {"sensor_noise": 0.02}),
                                           ("hjgym/Blimp-v0", {"disturbance": "random"}),
                                           ("hjgym/RocketLanding-v0", {"action_repeat": 5})])
def test_determinism_under_a_seed(env_id, kwargs):
    def rollout(seed):
        env = gym.make(env_id, **kwargs)
        env.action_space.seed(seed)
        out = [env.reset(seed=seed)]
        for _ in range(30):
            out.append(env.step(env.action_space.sample()))
            if out[-1][2] or out[-1][3]:
                out.append(env.reset())
        return out

    a, b, c = rollout(7), rollout(7), rollout(8)
    assert repr(a) == repr(b)
    assert repr(a) != repr(c)





def wrapped(x, dims):
    x = np.array(x, np.float64)
    for i in dims:
        x[i] = (x[i] + math.pi) % (2 * math.pi) - math.pi
    return x


@pytest.mark.parametrize("env_id,kwargs,x0,u", [
    ("hjgym/DubinsClutter-v0", {}, (1.0, 0.6, 3.1), (0.7,)),
    ("hjgym/Blimp-v0", {"substeps": 3}, (2.0, 2.0, 2.0, 0.3), (0.5, -2.0)),
    ("hjgym/RocketLanding-v0", {"action_repeat": 4}, (60.0, 70.0, 0.2, -5.0, 3.0, 0.5), (120.0, -80.0)),
])
def test_one_step_is_rk4_of_the_dynamics_object(env_id, kwargs, x0, u):
    env = gym.make(env_id, **kwargs).unwrapped
    obs, _ = env.reset(seed=0, options={"state": x0})
    np.testing.assert_allclose(obs, wrapped(x0, env.dynamics.angle_dims), atol=1e-5)
    obs, *_ = env.step(np.asarray(u, np.float32))
    core = env.core
    d = np.zeros(env.dynamics.disturbance_dim) if env.dynamics.disturbance_dim else None
    expected = wrapped(rk4_reference(env.dynamics, x0, u, d, core.dt / core.substeps, core.substeps),
                       env.dynamics.angle_dims)
    np.testing.assert_allclose(env.state, expected, rtol=2e-6, atol=2e-5)
    np.testing.assert_array_equal(obs, env.state)
    assert env.time == pytest.approx(core.dt)


def test_blimp_adversarial_disturbance_is_d_star_of_the_value_gradient(blimp_vf):
    env = gym.make("hjgym/Blimp-v0", disturbance="adversarial", value_function=blimp_vf).unwrapped
    x0, u = np.array([3.0, 2.0, 2.5, 0.8]), np.array([0.2, 1.0], np.float32)
    env.reset(options={"state": x0})
    env.step(u)
    dyn = env.dynamics
    d_star = np.asarray(dyn.optimal_disturbance(jnp.asarray(x0, jnp.float32), blimp_vf.gradient(x0), "safety"))
    assert np.linalg.norm(d_star) == pytest.approx(0.5, abs=1e-5)
    expected = rk4_reference(dyn, x0, u, d_star, env.core.dt / env.core.substeps, env.core.substeps)
    np.testing.assert_allclose(env.state, wrapped(expected, (3,)), rtol=2e-6, atol=2e-5)
    calm = gym.make("hjgym/Blimp-v0").unwrapped
    calm.reset(options={"state": x0})
    calm.step(u)
    assert np.linalg.norm(calm.state[:2] - env.state[:2]) > 0.01


def test_random_disturbance_stays_in_the_ball_and_moves_the_blimp():
    env = gym.make("hjgym/Blimp-v0", disturbance="random").unwrapped
    calm = gym.make("hjgym/Blimp-v0").unwrapped
    x0 = np.array([2.0, 2.0, 2.0, 0.0])
    for e in (env, calm):
        e.reset(seed=1, options={"state": x0})
    ds = [env.core.disturbances([np.random.default_rng(i)], np.ones(1, bool))[0] for i in range(200)]
    assert max(np.linalg.norm(ds, axis=1)) <= 0.5 + 1e-6 and np.mean(np.linalg.norm(ds, axis=1)) > 0.25
    env.step(np.zeros(2, np.float32))
    calm.step(np.zeros(2, np.float32))
    assert not np.allclose(env.state, calm.state)
    assert np.linalg.norm(env.state[:2] - calm.state[:2]) <= 0.5 * env.core.dt + 1e-5


@pytest.mark.parametrize("env_id", [i if i == "hjgym/DubinsClutter-v0" else pytest.param(i, marks=pytest.mark.slow)
                                    for i in IDS])  # the fast loop draws one
def test_rgb_array_is_a_real_picture(env_id, request):
    def frame(**kwargs):
        env = gym.make(env_id, render_mode="rgb_array", **kwargs)
        env.reset(seed=0)
        for _ in range(8):
            env.step(env.action_space.high * 0.3)
        return env.render()

    plain = frame()
    assert plain.dtype == np.uint8 and plain.ndim == 3 and plain.shape[2] == 3 and min(plain.shape[:2]) >= 300
    assert plain.std() > 20 and len(np.unique(plain.reshape(-1, 3), axis=0)) > 50
    vf = small_vf(env_id, request, physics_own=False) or RocketStandIn()
    shown = frame(value_function=vf)  # the BRT slice appears once a value function is at hand
    assert shown.shape == plain.shape and np.mean(np.any(shown != plain, axis=2)) > 0.01


def test_dubins_render_draws_the_inflation_that_l_has():
    """The dashed inflation is l(x) = 0 exactly: disks grown by the robot's radius, the box as a
    rounded rectangle (its corners are quarter circles, as l's Euclidean distance has them) and
    the walls moved in."""
    from matplotlib.path import Path

    from hjgym.envs.rendering import rounded_box
    from hjgym.problems import DUBINS_LAYOUT as lay

    env = gym.make("hjgym/DubinsClutter-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    scene, target = env.unwrapped.core._scene, env.unwrapped.target_function
    assert len(scene.inflation) == len(lay.circles) + len(lay.boxes) + 1
    outlines = [patch.get_path().transformed(patch.get_patch_transform()) for patch in scene.inflation]
    boundary = np.concatenate([curve(np.linspace(0.0, 1.0, 9)) for outline in outlines
                               for curve, _ in outline.iter_bezier()])
    box, r = outlines[len(lay.circles)], lay.robot_radius
    x1, y1 = lay.boxes[0][2:]
    corner_out, corner_in = (x1 + 0.8 * r, y1 + 0.8 * r), (x1 + 0.6 * r, y1 + 0.6 * r)  # 1.13 r and 0.85 r away
    pts = np.concatenate([boundary, [corner_out, corner_in]])
    l_values = np.asarray(target(jnp.asarray(np.column_stack([pts, np.zeros(len(pts))]), jnp.float32)))  # one call
    assert np.max(np.abs(l_values[:-2])) < 1e-4, "a drawn inflation point off the zero level of l"
    assert l_values[-2] > 0 > l_values[-1]
    assert not box.contains_point(corner_out) and box.contains_point(corner_in), "square corners"
    assert box.contains_point((x1 + 0.99 * r, 0.5 * (lay.boxes[0][1] + y1)))  # the flat side is r out
    unit = Path(rounded_box((0, 0), (1, 2), 0.5, per_quarter=4))
    assert unit.contains_point((-0.49, 1.0)) and not unit.contains_point((-0.4, -0.4))
    with pytest.raises(ValueError, match="radius > 0; got -0.1"):
        rounded_box((0, 0), (1, 1), -0.1)
    with pytest.raises(ValueError, match=r"lo=\[2.0, 0.0\]"):
        rounded_box((2, 0), (1, 1), 0.1)


def test_bad_construction_and_start_values_are_named():
    """NaN violation_penalty gave NaN rewards, an infinite horizon was accepted, a start state outside
    the arena got wrong clearances, a NaN action_tolerance silently clipped: each is an error."""
    with pytest.raises(ValueError, match="violation_penalty must be a finite number >= 0; got nan"):
        gym.make("hjgym/DubinsClutter-v0", violation_penalty=float("nan"))
    with pytest.raises(ValueError, match="horizon must be a positive finite number"):
        gym.make("hjgym/Blimp-v0", horizon=float("inf"))
    with pytest.raises(ValueError, match="dt must be a positive finite number of seconds; got '0.05'"):
        gym.make("hjgym/DubinsClutter-v0", dt="0.05")
    from hjgym.harness import EvalConfig

    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        EvalConfig.make("hjgym/DubinsClutter-v0", seed=-1)
    env = gym.make("hjgym/DubinsClutter-v0")
    with pytest.raises(ValueError, match=r"outside the arena: y = 7 is not in \[0, 5.6\]"):
        env.reset(options={"state": [1.0, 7.0, 0.0]})
    env.reset(options={"state": [1.0, 0.6, 7.0]})  # an angle is wrapped, not refused
    with pytest.raises(ValueError, match="action_tolerance must be a finite number >= 0; got nan"):
        SafetyFilterWrapper(env, "none", action_tolerance=float("nan"))
