"""Filtered environment steps per second: stable-baselines3 through the filter wrapper against the
filter inside a jitted JAX loop (issue 18), same environment, same filter, same value function.

Rows, all in one process (the machine's noise hits both sides alike):

* ``SB3 PPO learn``: what ``hjgym train ENV --filter F`` runs -- PPO (stable-baselines3, torch,
  ALGO_DEFAULTS) on ``--sb3-envs`` copies of ``SafetyFilterWrapper(gym.make(ENV))`` in a
  DummyVecEnv -- counted in environment steps per second of ``model.learn`` (collection and
  updates together: the end-to-end throughput a user waits on);
* ``vector wrapper``: `VectorSafetyFilterWrapper` over the native vector env, random actions, no
  learning (the fastest the Python path steps);
* ``JAX PPO train``: ``hjgym train --backend jax`` -- `hjgym.baselines.jax_ppo.train_ppo` (4 epochs
  per update by default, ``--ppo-epochs 10`` for SB3's) on the
  filtered functional env, collection and updates together, the compiled update's first call left out;
* ``jitted loop``: `hjgym.wrappers.functional.make_filtered` stepped by `hjgym.envs.functional.rollout`
  (``lax.scan`` over time, ``vmap`` over ``N`` environments), with a random policy and with a
  2 x 64 tanh MLP Gaussian policy of SB3's default size drawing the actions (PPO's collection
  stage without the update); compile time reported apart, the best of ``--repeats`` runs.

The ratio of ``JAX PPO train`` against ``SB3 PPO learn`` is the issue's target (>= 100x end to
end); the jitted loop's rows have no update, so they bound the collection side.

With ``--sac``, the off-policy pair instead: ``SB3 SAC learn`` (stable-baselines3's SAC, its
defaults: one environment, one gradient step per step, 2 x 256 ReLU, batch 256) against ``JAX SAC
train`` (`hjgym.baselines.jax_sac`: ``--sac-envs`` environments and as many gradient steps per
iteration, the same ratio, networks and batch), steps per second after the warm-up and the first
compiled chunk. SAC's cost is its gradient steps, which neither side can batch away at one step
per environment step: this ratio measures the learner, not the environment.

    python bench/training.py [--env dubins] [--grid 41x101x61] [--filters least_restrictive,smooth_blending]
    python bench/training.py --sac [--sac-steps 2000] [--sac-envs 8]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

import hjgym
from hjgym._machine import cpu_model
from hjgym.envs.functional import rollout
from hjgym.wrappers import VectorSafetyFilterWrapper
from hjgym.wrappers.functional import make_filtered

PARAMS = {"smooth_blending": {"gamma": 4.0}}


def _sb3_learn(env_id, name, vf, steps, n_envs):
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    from hjgym.baselines.sb3 import algorithm_class
    from hjgym.baselines.training import ALGO_DEFAULTS, TrainConfig, make_training_env

    torch.set_num_threads(1)
    config = TrainConfig(env_id, filter=name, gamma=PARAMS.get(name, {}).get("gamma"), n_envs=n_envs, steps=steps)
    vec = make_vec_env(lambda: make_training_env(config, vf), n_envs=n_envs, seed=0)
    model = algorithm_class("ppo")("MlpPolicy", vec, seed=0, device="cpu", verbose=0, **ALGO_DEFAULTS["ppo"])
    model.learn(total_timesteps=n_envs * ALGO_DEFAULTS["ppo"]["n_steps"])  # warm-up: the filter's compilation
    started = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    wall = time.perf_counter() - started
    vec.close()
    return steps / wall


def _vector_wrapper(env_id, name, vf, n, steps):
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", value_function=vf)
    wrapped = VectorSafetyFilterWrapper(venv, name, report_time=False, **PARAMS.get(name, {}))
    wrapped.reset(seed=0)
    rng = np.random.default_rng(0)
    lo, hi = venv.single_action_space.low, venv.single_action_space.high
    actions = rng.uniform(lo, hi, (steps + 20, n, len(lo))).astype(np.float32)
    for a in actions[:20]:
        wrapped.step(a)
    started = time.perf_counter()
    for a in actions[20:]:
        wrapped.step(a)
    return n * steps / (time.perf_counter() - started)


def _mlp(key, sizes):
    params = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        key, k = jax.random.split(key)
        params.append((jax.random.normal(k, (a, b)) / np.sqrt(a), jnp.zeros(b)))
    return params


def _jitted(env, n, steps, repeats, policy_kind):
    m = env.env.dynamics.control_dim
    lo, hi = env.env.action_low, env.env.action_high
    net = _mlp(jax.random.key(1), [env.env.state_dim, 64, 64, m])

    def policy(obs, key):
        if policy_kind == "random":
            return jax.random.uniform(key, (m,), jnp.float32, lo, hi)
        h = (obs - env.env.obs_low) / (env.env.obs_high - env.env.obs_low) * 2 - 1
        for w, b in net[:-1]:
            h = jnp.tanh(h @ w + b)
        mean = h @ net[-1][0] + net[-1][1]
        return jnp.clip(mean + 0.3 * jax.random.normal(key, (m,)), lo, hi)

    @jax.jit
    def run(env, key):  # the env is an argument: its value function stays data, not constants
        def one(k):
            k0, k1 = jax.random.split(k)
            _, state = env.reset(k0)
            _, trace = rollout(env, policy, k1, state, steps)
            return trace[3].sum(), trace[5]["safety_filter"]["intervened"].mean()

        return jax.vmap(one)(jax.random.split(key, n))

    started = time.perf_counter()
    jax.block_until_ready(run(env, jax.random.key(0)))
    compile_s = time.perf_counter() - started
    best = np.inf
    for r in range(repeats):
        started = time.perf_counter()
        cost, intervened = jax.block_until_ready(run(env, jax.random.key(r + 1)))
        best = min(best, time.perf_counter() - started)
    return n * steps / best, compile_s, float(np.sum(cost)), float(np.mean(intervened))


def _jax_ppo(env, n, steps, epochs=None):
    """End-to-end PPO training throughput (`hjgym.baselines.jax_ppo`, 128 steps per env and update,
    8 minibatches, ``epochs`` passes: PPOConfig's 4 by default, SB3's 10 with ``--ppo-epochs 10``):
    steps/s after the first update (its compilation)."""
    from hjgym.baselines.jax_ppo import PPOConfig, train_ppo

    config = PPOConfig(total_steps=steps, num_envs=n, num_steps=128, **({} if epochs is None else {"epochs": epochs}))
    _, history = train_ppo(env, config)
    first = history[0]
    rate = (history[-1]["steps"] - first["steps"]) / (history[-1]["wall_s"] - first["wall_s"])
    return rate, first["wall_s"], sum(r["violations"] for r in history), np.mean([r["interventions"] for r in history])


def _sb3_sac_learn(env_id, name, vf, steps):
    """stable-baselines3's SAC at its defaults on one filtered env: steps/s of ``learn`` after a
    warm-up that fills ``learning_starts`` and takes a first gradient step (the filter's compilation)."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    from hjgym.baselines.sb3 import algorithm_class
    from hjgym.baselines.training import ALGO_DEFAULTS, TrainConfig, make_training_env

    torch.set_num_threads(2)
    config = TrainConfig(env_id, algo="sac", filter=name, gamma=PARAMS.get(name, {}).get("gamma"), n_envs=1,
                         steps=steps)
    vec = make_vec_env(lambda: make_training_env(config, vf), n_envs=1, seed=0)
    settings = ALGO_DEFAULTS["sac"]
    model = algorithm_class("sac")("MlpPolicy", vec, seed=0, device="cpu", verbose=0, **settings)
    model.learn(total_timesteps=settings["learning_starts"] + 50)
    started = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    wall = time.perf_counter() - started
    vec.close()
    return steps / wall


def _jax_sac(env, n, steps):
    """End-to-end SAC training throughput (`hjgym.baselines.jax_sac` at its defaults but ``n``
    envs, ``n`` gradient steps per iteration): steps/s of the learning chunks after the first one
    (its compilation)."""
    from hjgym.baselines.jax_sac import SACConfig, train_sac

    config = SACConfig(total_steps=steps, num_envs=n)
    _, history = train_sac(env, config)
    first = history[config.warmup_chunks]
    rate = (history[-1]["steps"] - first["steps"]) / (history[-1]["wall_s"] - first["wall_s"])
    return rate, sum(r["violations"] for r in history), np.mean([r["interventions"] for r in history])


def _sac_rows(env_id, filters, vf, args):
    print("| filter | path | envs | gradient steps per env step | steps/s | vs SB3 SAC learn | notes |")
    print("|---|---|---|---|---|---|---|")
    for name in filters:
        sb3 = _sb3_sac_learn(env_id, name, vf, args.sac_steps)
        print(f"| {name} | SB3 SAC learn (torch, 2 threads) | 1 | 1 | {sb3:,.0f} | 1 | {args.sac_steps} steps |",
              flush=True)
        env = make_filtered(env_id, name, value_function=vf, **PARAMS.get(name, {}))
        for n in (int(b) for b in args.sac_envs.split(",")):
            steps = max(4 * 64 * n, 1000 + 3 * 64 * n)
            rate, violations, intervened = _jax_sac(env, n, steps)
            print(f"| {name} | JAX SAC train (hjgym.baselines.jax_sac) | {n} | 1 | {rate:,.0f} | {rate / sb3:.1f}x | "
                  f"{steps} steps; violations {violations:g}; intervened {intervened:.1%} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="dubins")
    ap.add_argument("--grid", default="41x101x61", help="the value function's grid ('default': the problem's)")
    ap.add_argument("--filters", default="least_restrictive,smooth_blending")
    ap.add_argument("--sb3-steps", type=int, default=8192)
    ap.add_argument("--sb3-envs", type=int, default=4)
    ap.add_argument("--wrapper-envs", type=int, default=16)
    ap.add_argument("--batches", default="16,1024,8192", help="numbers of environments of the jitted loop")
    ap.add_argument("--steps", type=int, default=200, help="steps per environment of the jitted loop")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ppo-envs", default="64,256", help="numbers of environments of the JAX PPO rows")
    ap.add_argument("--ppo-steps", type=int, default=300_000, help="steps of each JAX PPO row")
    ap.add_argument("--ppo-epochs", type=int, default=None,
                    help="PPO epochs per update (default: PPOConfig's 4; SB3's default is 10)")
    ap.add_argument("--skip-loop", action="store_true", help="leave out the jitted-loop rows")
    ap.add_argument("--sac", action="store_true", help="the SAC rows (SB3 against JAX) instead of the PPO ones")
    ap.add_argument("--sac-steps", type=int, default=2000, help="steps of the SB3 SAC row")
    ap.add_argument("--sac-envs", default="8", help="numbers of environments of the JAX SAC rows")
    args = ap.parse_args()
    from hjgym.envs import resolve_env_id

    env_id = resolve_env_id(args.env, hjgym_only=True)
    core = hjgym.envs.env_core_class(env_id)
    grid = None if args.grid == "default" else tuple(int(s) for s in args.grid.split("x"))
    vf = hjgym.value_function(core.problem_name, grid_shape=grid, out_of_domain="clamp")
    print(f"# {env_id}, value function {'x'.join(map(str, vf.grid.shape))}, {cpu_model()}, "
          f"jax {jax.__version__}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    if args.sac:
        _sac_rows(env_id, args.filters.split(","), vf, args)
        return
    print("| filter | path | envs | steps/s | vs SB3 PPO learn | notes |")
    print("|---|---|---|---|---|---|")
    for name in args.filters.split(","):
        sb3 = _sb3_learn(env_id, name, vf, args.sb3_steps, args.sb3_envs)
        print(f"| {name} | SB3 PPO learn | {args.sb3_envs} | {sb3:,.0f} | 1 | {args.sb3_steps} steps |", flush=True)
        wrapper = _vector_wrapper(env_id, name, vf, args.wrapper_envs, 300)
        print(f"| {name} | vector wrapper, random actions | {args.wrapper_envs} | {wrapper:,.0f} | "
              f"{wrapper / sb3:.1f}x | no learning |", flush=True)
        env = make_filtered(env_id, name, value_function=vf, **PARAMS.get(name, {}))
        for n in (int(b) for b in args.ppo_envs.split(",")):
            rate, first_s, violations, intervened = _jax_ppo(env, n, args.ppo_steps, args.ppo_epochs)
            epochs = "" if args.ppo_epochs is None else f", {args.ppo_epochs} epochs"
            print(f"| {name} | JAX PPO train (hjgym.baselines.jax_ppo{epochs}) | {n} | {rate:,.0f} | "
                  f"{rate / sb3:,.0f}x | "
                  f"{args.ppo_steps} steps; first update (compile) {first_s:.1f} s; violations {violations:g}; "
                  f"intervened {intervened:.1%} |", flush=True)
        for kind in () if args.skip_loop else ("random", "mlp"):
            for n in (int(b) for b in args.batches.split(",")):
                rate, compile_s, cost, intervened = _jitted(env, n, args.steps, args.repeats, kind)
                print(f"| {name} | jitted loop, {kind} policy | {n} | {rate:,.0f} | {rate / sb3:,.0f}x | "
                      f"compile {compile_s:.1f} s; cost {cost:g}; intervened {intervened:.1%} |", flush=True)


if __name__ == "__main__":
    main()
