"""SAC in JAX (hjgym.baselines.jax_sac) and ``hjgym train --backend jax --algo sac``."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _systems import goal_env

from hjgym.baselines import load_agent
from hjgym.baselines.jax_sac import SACActor, SACConfig, load_sac_policy, save_sac_policy, train_sac
from hjgym.cli import main


@pytest.mark.slow  # 12k steps at one gradient step each, ~35 s
def test_sac_learns_to_drive_to_a_goal():
    """The car of the PPO test (a random policy reaches the goal in about one episode in ten):
    after 12k steps the return has risen and the goal is reached in most episodes, several times as
    often as under the warm-up's random actions (a broken target, actor loss or update leaves both
    there). Measured with seeds 0-2: the last four chunks reach the goal in 88-93% of episodes."""
    config = SACConfig(total_steps=12_288, num_envs=8, chunk=64, learning_starts=1024, hidden=(64, 64),
                       learning_rate=1e-3, seed=0)
    actor, history = train_sac(goal_env(), config)
    assert len(history) == config.chunks == 24 and history[-1]["steps"] == 12_288
    warm, last = history[:config.warmup_chunks], history[-4:]
    assert all(np.isnan(r["critic_loss"]) for r in warm) and not any(np.isnan(r["critic_loss"]) for r in last)

    def rate(rows):
        return sum(r["successes"] for r in rows) / sum(r["episodes"] for r in rows)

    assert np.mean([r["mean_return"] for r in last]) > np.mean([r["mean_return"] for r in warm]) + 3.0
    assert rate(last) > max(0.5, 3 * rate(warm)), (rate(warm), rate(last))
    assert history[-1]["ent_coef"] < history[config.warmup_chunks]["ent_coef"]  # alpha tuned down as it learns


def test_config_names_bad_settings_and_counts_steps():
    with pytest.raises(ValueError, match="num_envs must be a positive integer; got 0"):
        SACConfig(num_envs=0)
    with pytest.raises(ValueError, match="learning_starts must be an integer >= 0; got -1"):
        SACConfig(learning_starts=-1)
    with pytest.raises(ValueError, match="tau"):
        SACConfig(tau=0.0)
    c = SACConfig(total_steps=5000, num_envs=8, chunk=64, learning_starts=1000)
    assert c.gradient_steps == 8  # one gradient step per environment step by default
    assert (c.round_steps, c.warmup_chunks, c.chunks, c.planned_steps) == (512, 2, 10, 5120)
    assert SACConfig(total_steps=10, num_envs=8, chunk=64, learning_starts=1000).chunks == 3  # one learning chunk


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
def test_actor_actions_lie_in_the_box_and_its_log_probability_is_a_density():
    """Sampled actions lie in [low, high]; the log-probability ``sample`` gives is that of the
    squashed value's density, which integrates to 1 over (-1, 1): checked against its definition
    from the network's mean and standard deviation, then integrated on a fine grid (float64)."""
    actor = SACActor.init(jax.random.key(0), -np.ones(3), np.ones(3), np.array([-0.75]), np.array([0.25]), (16, 16))
    obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (64, 3)), jnp.float32)
    a, squashed, logp = jax.jit(jax.vmap(actor.sample))(obs, jax.random.split(jax.random.key(1), 64))
    a, squashed, logp = np.asarray(a), np.asarray(squashed, np.float64), np.asarray(logp, np.float64)
    assert np.all(a >= -0.75) and np.all(a <= 0.25) and np.all(np.isfinite(logp))
    np.testing.assert_allclose(a, -0.75 + 0.5 * (squashed + 1.0), atol=1e-6)
    mean, log_std = (np.asarray(v, np.float64)[:, 0] for v in actor._head(obs))

    def log_density(y, mu, log_sigma):  # of y = tanh(z), z ~ N(mu, sigma^2), as SB3 writes it (1e-6 floor)
        z = np.arctanh(np.clip(y, -1 + 1e-15, 1 - 1e-15))
        gauss = -0.5 * ((z - mu) / np.exp(log_sigma)) ** 2 - log_sigma - 0.5 * np.log(2 * np.pi)
        return gauss - np.log(1 - y ** 2 + 1e-6)

    np.testing.assert_allclose(logp, log_density(squashed[:, 0], mean, log_std), rtol=0, atol=1e-4)
    z = np.linspace(mean[0] - 8 * np.exp(log_std[0]), mean[0] + 8 * np.exp(log_std[0]), 200_001)
    y = np.tanh(z)
    assert abs(np.sum(np.exp(log_density(y[:-1], mean[0], log_std[0])) * np.diff(y)) - 1.0) < 1e-3


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_saved_policy_loads_bitwise_and_damage_is_refused(tmp_path):
    actor = SACActor.init(jax.random.key(0), -np.ones(3), np.ones(3), -np.ones(2), np.ones(2), (8, 8))
    path = save_sac_policy(actor, tmp_path / "policy.npz", {"note": "test"})
    loaded, header = load_sac_policy(path)
    obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (16, 3)), jnp.float32)
    assert np.array_equal(np.asarray(loaded.deterministic(obs)), np.asarray(actor.deterministic(obs)))
    assert header["meta"] == {"note": "test"}
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (tmp_path / "bad.npz").write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="bad.npz"):
        load_sac_policy(tmp_path / "bad.npz")


@pytest.mark.slow  # the filtered chunks' compilation, ~40 s
def test_cli_trains_sac_under_the_filter_without_a_violation_and_the_agent_loads(tmp_path, capsys, dubins_vf):
    """``hjgym train dubins --backend jax --algo sac --filter lr`` on 8 Dubins cars: the random
    warm-up and the first learning chunks under LR at its defaults (the small grid's safe level);
    the filter acts on a share of the steps, no step of training collides, and the agent loads."""
    out = tmp_path / "dubins-sac"
    rc = main(["train", "dubins", "--backend", "jax", "--algo", "sac", "--filter", "lr", "--steps", "1000",
               "--value-grid", ",".join(map(str, dubins_vf.grid.shape)), "--quiet", "--algo-kwargs", "chunk=32",
               "--algo-kwargs", "learning_starts=256", "--algo-kwargs", "hidden=[16,16]", "--eval-episodes", "1",
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "SAC runs compiled chunks of 256 steps (8 envs x chunk 32, 1 of them random actions" in text
    assert "so it trains 1,024 steps" in text
    config = json.loads((out / "config.json").read_text())
    assert config["backend"] == "jax" and config["train"]["algo"] == "sac" and config["training"]["timesteps"] == 1024
    assert config["sac"]["hidden"] == [16, 16] and config["sac"]["gradient_steps"] == 8
    assert config["training"]["violations"] == 0 and 0.02 * 1024 < config["training"]["interventions"] < 0.98 * 1024
    rows = (out / "updates.csv").read_text().splitlines()
    assert rows[0].split(",")[7:10] == ["critic_loss", "actor_loss", "ent_coef"] and len(rows) == 4 + 1
    controller = load_agent(out)
    actor, _ = load_sac_policy(out / "policy.npz")
    x = np.array([1.0, 0.6, 0.1], np.float32)
    # the controller is the file's policy (jitted there, eager here: float32 rounding of the action's range apart)
    np.testing.assert_allclose(controller(x), np.asarray(actor.deterministic(jnp.asarray(x))), rtol=0,
                               atol=16 * np.finfo(np.float32).eps * 1.5)
    assert -0.75 <= float(controller(x)[0]) <= 0.75


def test_cli_names_an_unknown_sac_setting_before_any_work(capsys):
    assert main(["train", "dubins", "--backend", "jax", "--algo", "sac", "--algo-kwargs", "num_steps=64",
                 "--quiet"]) == 2
    assert "unknown SAC settings ['num_steps']" in capsys.readouterr().err
