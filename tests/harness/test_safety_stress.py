"""The filters at their defaults against nominals that try to make them fail, at small size: 100
episodes per cell on the native vector environments (hjgym.harness.stress, the engine of
bench/safety_stress.py, which runs 1,000 per cell at the paper's grids).

Each default cell must show 0 violating episodes and a positive smallest signed distance; the
paper's continuous-time filter at level 0 in the same cells must be caught violating, so the run
can tell a failing filter from a safe one."""

from __future__ import annotations

import pytest

from hjgym.envs import BlimpVectorEnv, DubinsClutterPhysicsVectorEnv, DubinsClutterVectorEnv
from hjgym.harness.stress import stress_cell

EPISODES = 100


@pytest.mark.slow
@pytest.mark.parametrize("nominal", ["greedy", "seek"])
@pytest.mark.parametrize("name,params", [("least_restrictive", {}), ("smooth_least_restrictive", {}),
                                         ("smooth_blending", {"gamma": 4.0})], ids=["lr", "slr", "sb4"])
def test_default_filters_keep_the_dubins_car_out(dubins_vf, name, params, nominal):
    venv = DubinsClutterVectorEnv(num_envs=EPISODES, value_function=dubins_vf, horizon=10.0)
    r = stress_cell(venv, name, nominal, EPISODES, **params)
    assert r.step == pytest.approx(0.05) and r.level is not None and r.level > 0
    assert type(r.step) is float and type(r.level) is float  # plain numbers: the rows are written as JSON
    assert r.violating == 0 and r.min_signed_distance > 0, r
    assert r.intervention_rate > 0.05  # the nominal did push: the filter had work to do


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
def test_the_stress_run_catches_the_continuous_filter(dubins_vf):
    venv = DubinsClutterVectorEnv(num_envs=EPISODES, value_function=dubins_vf, horizon=10.0)
    r = stress_cell(venv, "smooth_blending", "greedy", EPISODES, gamma=4.0, step=None, level=0)
    assert r.step is None and r.level == 0.0
    assert r.violating > 0 and r.min_signed_distance < 0, r


@pytest.mark.slow
@pytest.mark.parametrize("nominal", ["greedy", "seek", "random"])
@pytest.mark.parametrize("name,params", [("least_restrictive", {}), ("smooth_blending", {"gamma": 4.0})],
                         ids=["lr", "sb4"])
def test_default_filters_keep_the_blimp_out_in_adversarial_wind(blimp_vf, name, params, nominal):
    venv = BlimpVectorEnv(num_envs=EPISODES, value_function=blimp_vf, disturbance="adversarial")
    r = stress_cell(venv, name, nominal, EPISODES, **params)
    assert r.level is not None and r.level > 0
    assert r.violating == 0 and r.min_signed_distance > 0, r


@pytest.mark.slow
def test_the_blimp_stress_run_catches_the_continuous_filter(blimp_vf):
    venv = BlimpVectorEnv(num_envs=EPISODES, value_function=blimp_vf, disturbance="adversarial")
    r = stress_cell(venv, "least_restrictive", "seek", EPISODES, step=None, level=0)
    assert r.violating > 0 and r.min_signed_distance < 0, r


@pytest.mark.slow
@pytest.mark.parametrize("name,params,nominal", [("least_restrictive", {}, "greedy"),
                                                  ("smooth_blending", {"gamma": 4.0}, "seek")], ids=["lr", "sb4"])
def test_default_filters_keep_the_physics_twin_out(dubins_physics_vf, name, params, nominal):
    """The pymunk body with actuator lag: filtered at its effective heading with the value function
    solved for its measured velocity error, the defaults keep every episode clear."""
    venv = DubinsClutterPhysicsVectorEnv(num_envs=EPISODES, value_function=dubins_physics_vf, horizon=10.0)
    r = stress_cell(venv, name, nominal, EPISODES, **params)
    assert r.level is not None and r.level > 0
    assert r.violating == 0 and r.min_signed_distance > 0, r
    assert r.intervention_rate > 0.05


@pytest.mark.slow
def test_a_value_function_of_other_dynamics_gets_a_warning(dubins_vf, dubins_physics_vf):
    """The kinematic car's value function on the physics twin: its safe level would be checked for a
    model without the body's velocity error, and the wrapper says so before it computes the level
    (on this coarse grid none is found against the filter model's disturbance: refused, the mismatch
    named); the matching one gets no warning."""
    import warnings

    from hjgym.wrappers import VectorSafetyFilterWrapper

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            VectorSafetyFilterWrapper(DubinsClutterPhysicsVectorEnv(num_envs=2, value_function=dubins_vf), "lr")
        except ValueError as exc:
            assert "no safe level" in str(exc) and "solved for other dynamics" in str(exc), exc
    assert any("solved for other dynamics" in str(w.message) for w in caught), [str(w.message) for w in caught]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        VectorSafetyFilterWrapper(DubinsClutterPhysicsVectorEnv(num_envs=2, value_function=dubins_physics_vf), "lr")
        VectorSafetyFilterWrapper(DubinsClutterVectorEnv(num_envs=2, value_function=dubins_vf), "lr")
