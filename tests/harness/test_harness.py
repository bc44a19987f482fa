"""The evaluation harness: rows, determinism, executors, resuming, import-path plug-ins, bad inputs."""

from __future__ import annotations

import json
import os
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import hjgym
from hjgym.envs.rocket import RocketLandingEnv
from hjgym.harness import (
    Blocked,
    EvalConfig,
    FilterSpec,
    NominalSpec,
    ResultStore,
    SpecError,
    evaluate,
    load_object,
    sweep,
)
from hjgym.harness.rows import TIMING_FIELDS
from hjgym.metrics import control_energy

ENV = "hjgym/DubinsClutter-v0"
# a short episode on a coarse grid: 3 s (60 steps) from near the start, which the zero action
# drives into the first disk unless a filter steers
SMALL = {"value_grid": [21, 51, 31], "horizon": 3.0}

PLUGIN = '''
import os
import numpy as np

class Turn:
    """A constant turn rate (a user's controller class taking the environment)."""
    def __init__(self, env, rate=0.2):
        self.rate = np.array([rate], np.float32)
        self.resets = []

    def __call__(self, obs):
        if os.environ.get("HJGYM_TEST_FAIL_SEED") == str(self.seed):
            raise RuntimeError("interrupted")
        return self.rate

    def reset(self, seed=None):
        self.seed = seed

def weave(obs):
    """A plain function controller."""
    return np.array([0.5 * np.sin(3.0 * obs[1])], np.float32)

def make_filter(env, gamma=1.0):
    """A user's filter factory: smooth blending built from the environment's protocol."""
    from hjgym.filters import SmoothBlending
    return SmoothBlending(env.dynamics, env.value_function(), "safety", gamma=gamma)

not_a_controller = 3
'''


@pytest.fixture(scope="module")
def cache(envs_cache):
    folder = envs_cache  # the tests' one cache folder (conftest.py)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HJGYM_CACHE_DIR", str(folder))  # inherited by spawned workers
        hjgym.value_function("dubins", grid_shape=SMALL["value_grid"], progress=False)
        yield folder


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    (tmp_path / "hjgym_test_plugin.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(tmp_path))
    return "hjgym_test_plugin"


def _results(rows):
    return [r.results() for r in rows]


def _configs():
    return [EvalConfig.make(ENV, "zero", "none", episodes=2, env_kwargs=SMALL, seed=3),
            EvalConfig.make(ENV, "zero", "smooth_blending", filter_params={"gamma": 2.0}, episodes=3,
                            env_kwargs=SMALL, seed=3),
            EvalConfig.make(ENV, "zero", "lr", filter_params={"epsilon": 0.05}, episodes=2, env_kwargs=SMALL,
                            seed=3)]


def test_rows_are_typed_and_measure_the_episode(cache):
    rows = evaluate(ENV, "zero", "none", episodes=2, seed=5, env_kwargs=SMALL)
    assert [r.episode for r in rows] == [0, 1] and [r.reset_seed for r in rows] == [5, 6]
    r = rows[0]
    assert r.mode == "safety" and r.dt == pytest.approx(0.05)
    assert r.config["filter"] == {"name": "none", "params": {}} and r.config["version"] == hjgym.__version__
    assert r.metrics.control_energy == 0.0 and r.metrics.jerk_energy == 0.0
    assert r.metrics.intervention_fraction == 0.0
    # the same episode by hand: total cost is minus the return, min distance over x_0..x_K
    env = gym.make(ENV, **SMALL)
    _, info = env.reset(seed=5)
    ret, dist, steps, collided = 0.0, [info["signed_distance"]], 0, False
    while True:
        _, reward, term, trunc, info = env.step(np.zeros(1, np.float32))
        ret, steps = ret + reward, steps + 1
        dist.append(info["signed_distance"])
        collided |= info["collision"]
        if term or trunc:
            break
    assert r.metrics.steps == steps and r.metrics.total_cost == pytest.approx(-ret)
    assert r.metrics.min_distance == pytest.approx(min(dist))
    assert r.metrics.violations == int(collided) and r.outcome == ("collision" if collided else "truncated")
    flat = r.to_dict()
    assert json.loads(json.dumps(flat)) == flat and set(TIMING_FIELDS) <= set(flat)


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_filters_intervene_and_traces_agree_with_rows(cache):
    towards_a_disk = [(0.65, 1.0, 0.0), (1.0, 0.6, 0.0)]
    config = EvalConfig.make(ENV, "zero", "sb", filter_params={"gamma": 2.0}, start_states=towards_a_disk,
                             env_kwargs=SMALL)
    result = sweep([config], record_traces=1)
    row = result.rows[0]
    trace = result.traces[row.key]
    assert len(result.traces) == 1
    k = row.metrics.steps
    assert trace.state.shape == (k + 1, 3) and trace.action.shape == (k, 1) and trace.intervened.shape == (k,)
    assert row.metrics.control_energy == pytest.approx(control_energy(trace.action, row.dt))
    assert row.metrics.intervention_fraction == pytest.approx(trace.intervened.mean())
    assert 0 < row.metrics.intervention_fraction <= 1
    assert row.metrics.min_distance == pytest.approx(trace.signed_distance.min())
    assert row.metrics.filter_time.mean > 0 and row.metrics.nominal_time.mean > 0


@pytest.mark.slow  # 11 s on 2 cores: past the fast loop's budget of 3 s a test
def test_start_states_and_determinism_under_a_seed(cache):
    starts = [(1.0, 0.6, 0.1), (0.8, 0.7, -0.2)]
    a = evaluate(ENV, "zero", "sb", gamma=2.0, start_states=starts, env_kwargs=SMALL)
    b = evaluate(ENV, "zero", "sb", gamma=2.0, start_states=starts, env_kwargs=SMALL, chunk_size=1)
    assert _results(a) == _results(b)
    assert a[0].config["start_state"] == list(starts[0])
    assert a[0].key != a[1].key
    c = evaluate(ENV, "zero", "sb", gamma=2.0, episodes=2, seed=11, env_kwargs=SMALL)
    d = evaluate(ENV, "zero", "sb", gamma=2.0, episodes=2, seed=11, env_kwargs=SMALL)
    assert _results(c) == _results(d)
    e = evaluate(ENV, "zero", "sb", gamma=2.0, episodes=2, seed=12, env_kwargs=SMALL)
    assert e[0].results() == d[1].results() | {"key": e[0].key, "seed": 12, "episode": 0}


@pytest.fixture(scope="module")
def in_process(cache):
    """The reference: `_configs()[1:]` swept sequentially in this process, in chunks of 2."""
    return _results(sweep(_configs()[1:], chunk_size=2).rows)


@pytest.mark.slow
def test_process_pool_gives_the_same_rows(cache, in_process):
    pooled = sweep(_configs()[1:], chunk_size=2, workers=2)
    assert _results(pooled.rows) == in_process


@pytest.mark.slow
def test_ray_backend_gives_the_same_rows(cache, in_process):
    ray = pytest.importorskip("ray")
    try:
        distributed = sweep(_configs()[1:], chunk_size=3, backend="ray", workers=2)  # other chunks, same rows
    finally:
        ray.shutdown()
    assert _results(distributed.rows) == in_process


def test_resume_skips_finished_rows(cache, tmp_path, plugin, monkeypatch):
    path = tmp_path / "results.jsonl"
    configs = [EvalConfig.make(ENV, f"{plugin}:Turn", "sb", filter_params={"gamma": 2.0}, episodes=4,
                               env_kwargs=SMALL)]
    # interrupted: the controller fails on the third episode (seed 2); the first chunk is stored
    monkeypatch.setenv("HJGYM_TEST_FAIL_SEED", "2")
    with pytest.raises(RuntimeError, match="interrupted"):
        sweep(configs, store=path, chunk_size=2)
    assert len(ResultStore(path).load()) == 2
    monkeypatch.delenv("HJGYM_TEST_FAIL_SEED")
    resumed = sweep(configs, store=path, chunk_size=2)
    assert (resumed.computed, resumed.reused) == (2, 2)
    again = sweep(configs, store=path, chunk_size=2)
    assert (again.computed, again.reused) == (0, 4)
    assert _results(again.rows) == _results(sweep(configs).rows)  # resumed rows equal a fresh run's

    # a torn last line, a hand-edited row and a row of another version are never taken as valid
    lines = path.read_text().splitlines()
    edited = json.loads(lines[1])
    edited["total_cost"] = -1.0
    edited["seed"] = 99
    stale = json.loads(lines[2])
    stale["version"] = "0.0.0-old"
    path.write_text("\n".join([lines[0], json.dumps(edited), json.dumps(stale), lines[3][: len(lines[3]) // 2]]))
    with pytest.warns(RuntimeWarning, match="skipped"):
        store = ResultStore(path)
        assert len(store.load()) == 1
    fixed = sweep(configs, store=store, chunk_size=1)
    assert (fixed.computed, fixed.reused) == (3, 1)
    assert len(ResultStore(path).load()) == 4
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary files


def test_import_path_plugins(cache, plugin):
    rows = evaluate(ENV, f"{plugin}:Turn", "none", nominal_kwargs={"rate": -0.3}, episodes=1, env_kwargs=SMALL)
    assert rows[0].metrics.control_energy == pytest.approx(0.09 * rows[0].metrics.duration_s)
    rows = evaluate(ENV, f"{plugin}:weave", f"{plugin}:make_filter", gamma=2.0, episodes=1, env_kwargs=SMALL)
    builtin = evaluate(ENV, f"{plugin}:weave", "smooth_blending", gamma=2.0, step=None, episodes=1,  # as the plugin
                       env_kwargs=SMALL)
    drop = ("key", "filter", "label")
    assert {k: v for k, v in rows[0].results().items() if k not in drop} == \
        {k: v for k, v in builtin[0].results().items() if k not in drop}
    assert rows[0].config["filter"] == {"name": f"{plugin}:make_filter", "params": {"gamma": 2.0}}


def test_an_out_of_bounds_policy_is_an_error_not_clipped(cache, plugin):
    """A controller past the action space (|u| <= 0.75) stops the entry with the value named, even
    unfiltered, instead of clipping it and counting an intervention."""
    with pytest.raises(ValueError, match=r"action array\(\[2\.\].*outside the action space \[\[-0\.75\], \[0\.75\]\]"):
        evaluate(ENV, f"{plugin}:Turn", "none", nominal_kwargs={"rate": 2.0}, episodes=1, env_kwargs=SMALL)


def test_bad_specs_give_clear_errors(cache, plugin):
    with pytest.raises(SpecError, match="unknown filter 'smooth'.*smooth_blending"):
        FilterSpec.make("smooth")
    with pytest.raises(SpecError,
                       match="takes parameters \\['epsilon', 'step', 'level'\\]; got unexpected \\['gamma'\\]"):
        FilterSpec.make("lr", gamma=2.0)
    with pytest.raises(SpecError, match="not an import path"):
        load_object("no colon here")
    with pytest.raises(SpecError, match="cannot import module 'no_such_pkg.mod'"):
        evaluate(ENV, "no_such_pkg.mod:Policy", "none", episodes=1, env_kwargs=SMALL)
    with pytest.raises(SpecError, match="has no attribute 'Missing'"):
        evaluate(ENV, f"{plugin}:Missing", "none", episodes=1, env_kwargs=SMALL)
    with pytest.raises(SpecError, match="not a controller"):
        evaluate(ENV, f"{plugin}:not_a_controller", "none", episodes=1, env_kwargs=SMALL)
    with pytest.raises(SpecError, match="cannot make environment 'hjgym/Nope-v0'"):
        evaluate("hjgym/Nope-v0", "zero", "none", episodes=1)
    with pytest.raises(SpecError, match="episodes must be a positive integer"):
        EvalConfig.make(ENV, episodes=0)
    with pytest.raises(SpecError, match="episodes=3 but 1 start states"):
        EvalConfig.make(ENV, episodes=3, start_states=[(1.0, 0.6, 0.0)])
    with pytest.raises(ValueError, match="unknown backend 'spark'"):
        sweep(_configs()[:1], backend="spark")


def test_specs_labels_and_aliases():
    assert FilterSpec.make("pi*") == FilterSpec.make("reach")
    assert FilterSpec.make("sb", gamma=2).label == "SB gamma=2"
    assert FilterSpec.make("slr", epsilon=0.05).label == "SLR eps=0.05"
    assert FilterSpec.make("mpc").label == "none"
    assert NominalSpec.make("mpc").label == "MPC"
    spec = FilterSpec.make("smooth_blending", gamma=0.5)
    assert FilterSpec.from_dict(spec.to_dict()) == spec
    # None is a value for step and level (the paper's continuous-time filter), the default elsewhere
    paper = FilterSpec.make("lr", {"epsilon": 0.05, "step": None})
    assert paper.params == (("epsilon", 0.05), ("step", None)) and paper.label == "LR eps=0.05 continuous"
    assert FilterSpec.from_dict(json.loads(json.dumps(paper.to_dict()))) == paper
    assert FilterSpec.make("sb", gamma=2.0, epsilon=None).params == (("gamma", 2.0),)
    assert FilterSpec.make("lr", step=None) != FilterSpec.make("lr")


def test_a_spec_builds_the_filter_the_wrapper_builds(cache):
    """A spec silent on step and level gets the wrapper's safe defaults (sampled-data at the env's
    step, the safe level); step=None gives the paper's continuous-time filter at level 0."""
    env = gym.make(ENV, **SMALL)
    default = FilterSpec.make("lr").wrap(env)
    assert float(default.filter.step) == pytest.approx(0.05) and default.safe_level is not None
    assert float(default.filter.level) == pytest.approx(default.safe_level.level) and default.safe_level.level > 0
    paper = FilterSpec.make("lr", step=None).wrap(gym.make(ENV, **SMALL))
    assert paper.filter.step is None and float(paper.filter.level) == 0.0 and paper.safe_level is None
    sampled_at_zero = FilterSpec.make("sb", gamma=2.0, step="env", level=0).wrap(gym.make(ENV, **SMALL))
    assert float(sampled_at_zero.filter.step) == pytest.approx(0.05) and float(sampled_at_zero.filter.level) == 0.0


class _RocketWithoutValueFunction(RocketLandingEnv):
    """The rocket as it was before its network shipped: no value function to filter with."""

    def value_function(self):
        raise NotImplementedError("no value function for this test rocket (DeepReach not trained)")


def test_an_entry_without_a_value_function_is_blocked(cache):
    env_id = "hjgym-test/RocketWithoutValue-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=_RocketWithoutValueFunction)
    configs = [EvalConfig.make(env_id, "zero", "lr", episodes=1)]
    with pytest.raises(Blocked, match="no value function"):
        sweep(configs)
    result = sweep(configs + [EvalConfig.make(env_id, "zero", "none", episodes=1,
                                              env_kwargs={"horizon": 0.01})], on_blocked="skip")
    assert list(result.blocked) == [0] and "DeepReach" in result.blocked[0]
    assert len(result.rows) == 1 and result.rows[0].mode == "liveness" and result.rows[0].metrics.steps == 20


def test_environment_variable_is_restored(cache):
    assert os.environ["HJGYM_CACHE_DIR"] == str(cache)


def test_rocket_value_level_switch_reaches_the_filters():
    """``value_level`` picks the level of the shipped network, and the harness keeps the two apart."""
    from hjgym.harness.sweep import _VALUE_FUNCTIONS, _env_key, _make_env, _value_function_of

    learned, verified = (RocketLandingEnv(value_level=level) for level in ("learned", "verified"))
    assert float(learned.value_function().level) == 0.0
    delta = float(verified.value_function().level)
    assert delta < 0  # the verified set {V <= delta} lies inside the learned one
    x = np.array([60.0, 70.0, 0.0, 0.0, 0.0, 0.0], np.float32)
    v_learned, v_verified = (float(np.asarray(e.value_function().value(x, 0.0))) for e in (learned, verified))
    assert v_verified == pytest.approx(v_learned - delta, abs=1e-4)
    with pytest.raises(ValueError, match="'exact'"):
        RocketLandingEnv(value_level="exact")
    configs = [EvalConfig.make("hjgym/RocketLanding-v0", "zero", "lr", episodes=1, env_kwargs={"value_level": level})
               for level in ("learned", "verified")]
    try:
        levels = [float(_value_function_of(_make_env(c), c).level) for c in configs]
    finally:
        for c in configs:
            _VALUE_FUNCTIONS.pop(_env_key(c), None)
    assert levels == [0.0, pytest.approx(delta)]


def test_an_unreachable_ray_address_fails_fast_and_names_it(cache, capsys):
    """--backend ray --address bogus:1 waited over 300 s inside ray.init; now a TCP check names it."""
    import time

    from hjgym.cli import main
    from hjgym.harness.executors import _check_reachable

    with pytest.raises(ValueError, match="'bogus' is not host:port"):
        _check_reachable("bogus")
    started = time.perf_counter()
    with pytest.raises(ConnectionError, match="no Ray cluster answers at '127.0.0.1:1'"):
        _check_reachable("127.0.0.1:1", timeout_s=5)
    assert main(["evaluate", "dubins", "--episodes", "1", "--env-arg", "horizon=0.2", "--backend", "ray",
                 "--address", "ray://127.0.0.1:1", "--quiet"]) == 2
    assert "no Ray cluster answers at 'ray://127.0.0.1:1'" in capsys.readouterr().err
    assert time.perf_counter() - started < 60
