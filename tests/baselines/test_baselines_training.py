"""Training stable-baselines3 agents under a filter: ``hjgym train``, the recorder, loading agents."""

from __future__ import annotations

import csv
import json
import tempfile
import types

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from hjgym.baselines import SB3Controller, load_agent, make_controller  # noqa: E402
from hjgym.baselines.training import SafetyRecorder, TrainConfig, make_training_env, train  # noqa: E402
from hjgym.cli import main  # noqa: E402

SMALL_PPO = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}


def test_config_validates():
    with pytest.raises(ValueError, match="DubinsClutter"):
        TrainConfig("cartpole")
    with pytest.raises(ValueError, match="ppo"):
        TrainConfig("dubins", algo="dqn")
    with pytest.raises(ValueError, match="smooth_blending"):
        TrainConfig("dubins", filter="magic")
    assert TrainConfig("blimp", filter="sb").filter == "smooth_blending"


@pytest.mark.slow
def test_training_env_scales_observations_and_reports_the_filter(dubins_vf):
    config = TrainConfig("dubins", filter="least_restrictive", epsilon=0.05)
    env = make_training_env(config, dubins_vf)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs) and np.all(np.abs(obs) <= 1.0)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert {"cost", "safety_filter"} <= set(info) and "intervened" in info["safety_filter"]
    unfiltered = make_training_env(config, dubins_vf, filter="none")  # evaluation: the filter's params dropped
    assert unfiltered.env.filter.__class__.__name__ == "NoFilter"
    with pytest.raises(ValueError, match="takes parameters"):
        make_training_env(TrainConfig("dubins", filter="least_restrictive", gamma=2.0), dubins_vf)


def test_recorder_counts_violations_and_interventions():
    rec = SafetyRecorder(total_steps=4, progress=False)
    rec.model = types.SimpleNamespace(get_env=lambda: types.SimpleNamespace(num_envs=2))
    rec._on_training_start()
    steps = [
        ([{"cost": 0.0, "safety_filter": {"intervened": True}}, {"cost": 1.0}], [-1.0, -2.0], [False, True]),
        ([{"cost": 0.0, "safety_filter": {"intervened": False}, "is_success": True}, {"cost": 0.0}], [-1.0, -0.5],
         [True, False]),
    ]
    for k, (infos, rewards, dones) in enumerate(steps):
        rec.locals = {"infos": infos, "rewards": np.array(rewards), "dones": np.array(dones)}
        rec.num_timesteps = 2 * (k + 1)
        rec._on_step()
    assert rec.violations == 1.0 and rec.interventions == 1
    first, second = rec.rows
    assert (first["env"], first["violations"], first["return"], first["length"]) == (1, 1.0, -2.0, 1)
    assert (second["env"], second["interventions"], second["success"], second["return"]) == (0, 1, True, -2.0)
    assert second["cum_violations"] == 1.0 and second["timesteps"] == 4


@pytest.mark.slow
def test_short_ppo_run_under_smooth_blending_has_no_violations(tmp_path, dubins_vf):
    config = TrainConfig("dubins", algo="ppo", filter="smooth_blending", gamma=2.0, epsilon=0.05, steps=1024,
                         n_envs=2, algo_kwargs=SMALL_PPO, eval_episodes=1, value_grid=tuple(dubins_vf.grid.shape))
    result = train(config, tmp_path / "agent", progress=False, value_function=dubins_vf)
    s = result.summary
    assert s["training"]["timesteps"] >= 1024
    assert s["training"]["violations"] == 0.0
    assert s["training"]["interventions"] > 0  # the untrained policy wanders: the filter had work to do
    assert s["evaluation"]["filtered"]["violation_rate"] == 0.0
    assert s["learn_from"] == "proposed"
    for name in ("model.zip", "config.json", "episodes.csv"):
        assert (tmp_path / "agent" / name).is_file()
    rows = list(csv.DictReader(open(tmp_path / "agent" / "episodes.csv")))
    assert all(float(r["violations"]) == 0.0 for r in rows)

    agent = load_agent(tmp_path / "agent")
    assert isinstance(agent, SB3Controller)
    env = make_training_env(config, dubins_vf).env
    obs, _ = env.reset(seed=0)
    action = agent(obs)  # raw observations in: the controller scales them as in training
    assert env.action_space.contains(action)
    same = make_controller("agent", env, path=tmp_path / "agent" / "model.zip")
    assert np.array_equal(same(obs), action)


@pytest.mark.slow
def test_cli_train(tmp_path, capsys, monkeypatch):
    scratch = tmp_path / "tmp"  # where stable-baselines3's default logger would make an SB3-<date> folder
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    out = tmp_path / "blimp-ppo"
    rc = main(["train", "blimp", "--algo", "ppo", "--steps", "300", "--seed", "3", "--n-envs", "2", "--quiet",
               "--eval-episodes", "1", "--algo-kwargs", json.dumps(SMALL_PPO), "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "violations" in text and "saved" in text
    assert "rollouts of 256 steps (2 envs x n_steps), so it trains 512 steps" in text
    config = json.loads((out / "config.json").read_text())
    assert config["training"]["timesteps"] == 512
    assert config["train"]["env_id"] == "hjgym/Blimp-v0" and config["train"]["seed"] == 3
    assert config["command"].startswith("hjgym train blimp") and "--seed 3" in config["command"]
    assert config["machine"]["cores"] >= 1 and "stable-baselines3" in config["versions"]
    assert main(["train", "rocket", "--filter", "bogus", "--quiet"]) == 2
    assert not list(scratch.glob("SB3-*"))  # no empty logger folder left behind (torch keeps its own cache)


@pytest.mark.slow
def test_sac_trains_and_the_rocket_filter_uses_the_shipped_value_function(tmp_path):
    config = TrainConfig("rocket", algo="sac", steps=200, n_envs=1, eval_episodes=0, env_kwargs={"action_repeat": 20},
                         algo_kwargs={"learning_starts": 100, "batch_size": 32})
    result = train(config, tmp_path / "sac", progress=False)
    assert result.summary["training"]["timesteps"] >= 200
    # the rocket has no grid problem: the filter takes the environment's own (shipped neural) value function
    lr = TrainConfig("rocket", filter="least_restrictive", steps=64, n_envs=1, eval_episodes=0,
                     env_kwargs={"action_repeat": 20}, algo_kwargs={"n_steps": 64, "batch_size": 32})
    result = train(lr, tmp_path / "lr", progress=False)
    assert result.summary["training"]["timesteps"] >= 64


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_experiment_runs_resumes_and_summarizes(tmp_path, capsys):
    """``hjgym train-board``: trains, keeps finished runs, summarises, ships the ship_seed's agent."""
    from hjgym.boards.training import load_manifest

    manifest_path = tmp_path / "exp" / "manifest.json"
    manifest_path.parent.mkdir()
    manifest_path.write_text(json.dumps({
        "kind": "train-then-evaluate", "board": "tiny", "title": "Tiny training board",
        "seeds": [0], "n_envs": 1, "eval_episodes": 1, "ship_seed": 0,
        "agents_dir": str(tmp_path / "agents"),
        "envs": {"blimp": {"algo": "ppo", "steps": 128, "algo_kwargs": SMALL_PPO,
                           "arms": {"none": {"filter": "none", "label": "no filter"}}}}}))
    assert main(["train-board", str(manifest_path), "--quiet"]) == 0
    config = tmp_path / "exp" / "runs" / "blimp-none-s0" / "config.json"
    written = config.stat().st_mtime_ns
    assert main(["train-board", str(manifest_path), "--quiet"]) == 0  # finished runs are kept, not retrained
    assert config.stat().st_mtime_ns == written
    assert main(["train-board", str(manifest_path), "--summarize"]) == 0
    assert f"wrote {tmp_path / 'exp' / 'README.md'}" in capsys.readouterr().out
    results = json.loads((tmp_path / "exp" / "results.json").read_text())
    entry = results["envs"]["blimp"]["none"]
    assert entry["seeds"] == [0] and entry["commands"][0].startswith("hjgym train blimp")
    for name in ("results.json", "README.md", "training.png"):
        assert (tmp_path / "exp" / name).is_file()
    readme = (tmp_path / "exp" / "README.md").read_text()
    assert readme.startswith("# Tiny training board") and "Reproduce: `hjgym train-board " in readme
    # the one index lists the board with its kind and how many of its runs are finished
    assert ("| [Tiny training board](exp/README.md) | train-then-evaluate | `hjgym/Blimp-v0` | 1 of 1 training runs "
            "finished | 1 |") in (tmp_path / "README.md").read_text()
    assert (tmp_path / "agents" / "blimp-ppo-none" / "model.zip").is_file()
    assert not (tmp_path / "exp" / "runs" / "blimp-none-s0" / "model.zip").exists()
    manifest_path.write_text(json.dumps({"kind": "train-then-evaluate", "seeds": [0], "envs": {}, "sedes": 1}))
    with pytest.raises(ValueError, match="unknown manifest keys"):
        load_manifest(manifest_path)
    assert main(["train-board", str(manifest_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hjgym train-board:") and "sedes" in err
    # a manifest of another kind (no kind: an evaluate board) is named as such
    manifest_path.write_text(json.dumps({"board": "x", "seeds": [0], "envs": {}}))
    assert main(["train-board", str(manifest_path)]) == 2
    assert "is a 'evaluate' board, not 'train-then-evaluate'" in capsys.readouterr().err


def test_shipped_agents_load_and_act():
    import gymnasium as gym

    from hjgym.baselines import shipped_agents

    names = shipped_agents()
    if not names:
        pytest.skip("no agents shipped in this checkout")
    for name in names:
        agent = load_agent(name)
        train_cfg = agent.config["train"]
        env = gym.make(train_cfg["env_id"], **train_cfg["env_kwargs"])
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            action = agent(obs)
            assert env.action_space.contains(action), name
            obs, *_ = env.step(action)
