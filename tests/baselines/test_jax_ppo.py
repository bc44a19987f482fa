"""PPO in JAX (hjgym.baselines.jax_ppo) and ``hjgym train --backend jax`` (hjgym.baselines.jax_training)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _systems import goal_env

from hjgym.baselines import load_agent
from hjgym.baselines.jax_ppo import ActorCritic, PPOConfig, load_jax_policy, save_jax_policy, train_ppo
from hjgym.cli import main
from hjgym.wrappers.functional import make_filtered


@pytest.mark.slow  # 90k steps, ~15 s
def test_ppo_learns_to_drive_to_a_goal():
    """90k steps: the return rises and the policy reaches the goal several times as often as at
    the start (a broken gradient, advantage or update would leave both where they began)."""
    # 10 epochs (SB3's) on this small batch: the machinery's check, not the default's sample efficiency
    config = PPOConfig(total_steps=90_000, num_envs=32, num_steps=64, minibatches=4, epochs=10, seed=1)
    model, history = train_ppo(goal_env(), config)
    assert len(history) == config.updates and history[-1]["steps"] == config.updates * 32 * 64
    first, last = history[:3], history[-3:]

    def rate(rows):
        return sum(r["successes"] for r in rows) / sum(r["episodes"] for r in rows)

    def ret(rows):
        return np.mean([r["mean_return"] for r in rows])

    assert ret(last) > ret(first) + 4.0, (ret(first), ret(last))
    assert rate(last) > max(0.35, 3 * rate(first)), (rate(first), rate(last))
    assert history[-1]["std"] < history[0]["std"]  # the policy's exploration narrows as it learns


def test_config_names_bad_settings():
    with pytest.raises(ValueError, match="num_envs must be a positive integer; got 0"):
        PPOConfig(num_envs=0)
    with pytest.raises(ValueError, match="must be divisible by minibatches = 7"):
        PPOConfig(num_envs=4, num_steps=8, minibatches=7)
    with pytest.raises(ValueError, match="learning_rate must be a finite number; got nan"):
        PPOConfig(learning_rate=float("nan"))


@pytest.mark.slow  # the filtered update's compilation, ~20 s
def test_training_under_the_filter_never_violates(dubins_vf):
    """Five updates of 16 Dubins cars under LR at its defaults (the small grid's safe level): the
    filter acts on a share of the steps and no step of training collides. (The shapes are the CLI
    test's below: the compiled update is shared through the compilation cache.)"""
    env = make_filtered("hjgym/DubinsClutter-v0", "least_restrictive", value_function=dubins_vf)
    _, history = train_ppo(env, PPOConfig(total_steps=5 * 16 * 64, num_envs=16, num_steps=64))
    assert sum(r["violations"] for r in history) == 0
    assert all(0.05 < r["interventions"] < 0.95 for r in history), [r["interventions"] for r in history]


def test_saved_policy_loads_bitwise_and_damage_is_refused(tmp_path):
    model = ActorCritic.init(jax.random.key(0), -np.ones(3), np.ones(3), 1)
    path = save_jax_policy(model, tmp_path / "policy.npz", {"note": "test"})
    loaded, header = load_jax_policy(path)
    obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (16, 3)), jnp.float32)
    assert np.array_equal(np.asarray(loaded.mean(obs)), np.asarray(model.mean(obs)))
    assert np.array_equal(np.asarray(loaded.value(obs)), np.asarray(model.value(obs)))
    assert header["meta"] == {"note": "test"}
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (tmp_path / "bad.npz").write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="bad.npz"):
        load_jax_policy(tmp_path / "bad.npz")


@pytest.mark.slow  # 14 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("filter_name", ["lr", "none"])
def test_cli_trains_with_the_jax_backend_and_the_agent_loads(filter_name, tmp_path, capsys, dubins_vf):
    """The command trains, writes and loads; with the filter no step violates."""
    out = tmp_path / "dubins-jax"
    rc = main(["train", "dubins", "--backend", "jax", "--filter", filter_name, "--steps", "5000", "--n-envs", "16",
               "--value-grid", ",".join(map(str, dubins_vf.grid.shape)), "--algo-kwargs", "num_steps=64",
               "--eval-episodes", "1", "--quiet",
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "rollouts of 1,024 steps (16 envs x num_steps 64), so it trains 5,120 steps" in text
    assert "saved" in text and "policy.npz" in text
    config = json.loads((out / "config.json").read_text())
    assert config["backend"] == "jax" and config["training"]["timesteps"] == 5120
    assert config["learn_from"] == "proposed" and config["train"]["filter"] in ("least_restrictive", "none")
    if filter_name == "lr":
        assert config["training"]["violations"] == 0 and config["training"]["interventions"] > 0
    assert "--backend jax" in config["command"]
    assert (out / "updates.csv").read_text().count("\n") == 5 + 1
    controller = load_agent(out)
    model, _ = load_jax_policy(out / "policy.npz")
    x = np.array([1.0, 0.6, 0.1], np.float32)
    assert np.array_equal(controller(x), np.clip(np.asarray(model.mean(jnp.asarray(x))), -0.75, 0.75))
    assert main(["train", "dubins", "--backend", "jax", "--algo-kwargs", "n_steps=64", "--quiet"]) == 2
    assert "unknown PPO settings ['n_steps']" in capsys.readouterr().err
