"""``hjgym train``: an agent trained under a safety filter: stable-baselines3 (`hjgym.baselines.training`) or
PPO or SAC in JAX with the filter in the compiled loop (``--backend jax``, `hjgym.baselines.jax_training`).

Parsing the command line loads neither torch nor stable-baselines3; they load when it runs.
"""

from __future__ import annotations

import sys

from hjgym.cli._common import grid_shape
from hjgym.cli._options import MergeOptions

__all__ = ["add_parser", "run"]


#: environments per backend and algorithm when --n-envs is not given (a compiled loop makes many cheap;
#: SAC in JAX takes one gradient step per environment step, so more envs buy little there)
DEFAULT_ENVS = {("sb3", "ppo"): 4, ("sb3", "sac"): 4, ("jax", "ppo"): 64, ("jax", "sac"): 8}


def run(args) -> int:
    from hjgym._extras import MissingExtra, require

    if args.backend == "sb3":
        try:
            require("rl", "hjgym train")
        except MissingExtra as exc:
            print(f"hjgym train: {exc} (or train with --backend jax, which needs neither torch nor "
                  "stable-baselines3)", file=sys.stderr)
            return 2
    from hjgym.baselines.train_setup import TrainConfig, resolve_env_id, train_command

    n_envs = DEFAULT_ENVS[args.backend, args.algo] if args.n_envs is None else args.n_envs
    try:
        config = TrainConfig(env_id=args.env, algo=args.algo, filter=args.filter, gamma=args.gamma,
                             epsilon=args.epsilon, steps=args.steps, seed=args.seed, n_envs=n_envs,
                             env_kwargs=args.env_kwargs, value_grid=args.value_grid, algo_kwargs=args.algo_kwargs,
                             eval_episodes=args.eval_episodes, threads=args.threads, backend=args.backend)
        train, rollout, trained, files = _backend(config)
    except ValueError as exc:
        print(f"hjgym train: {exc}", file=sys.stderr)
        return 2
    short = resolve_env_id(args.env).split("/")[-1].split("-")[0].lower()
    suffix = "-jax" if config.backend == "jax" else ""
    out = args.out or f"runs/{short}-{config.algo}{suffix}-{config.filter}-s{config.seed}"
    print(f"training {config.algo} ({config.backend}) on {config.env_id} under filter {config.filter!r} for "
          f"{config.steps:,} steps (seed {config.seed}, {config.n_envs} envs) -> {out}")
    if trained != config.steps:
        print(f"note: {config.algo.upper()} {rollout}, so it trains {trained:,} steps")
    s = train(config, out, progress=not args.quiet, command=train_command(config, out)).summary
    t = s["training"]
    rate = f" ({t['steps_per_s']:,.0f} steps/s)" if "steps_per_s" in t else ""
    print(f"done in {s['wall_time_s']:.1f} s{rate}: {t['episodes']} episodes, {t['violations']:g} violations, "
          f"{t['interventions']} interventions during training")
    for name, ev in s["evaluation"].items():
        print(f"final policy, {name} ({ev['episodes']} episodes): return {ev['mean_return']:.2f} "
              f"+- {ev['std_return']:.2f}, violation rate {ev['violation_rate']:.2f}, "
              f"success rate {ev['success_rate']:.2f}")
    print(f"saved {out}/{files}")
    return 0


def _backend(config):
    """The backend's trainer, how its algorithm's steps come about (in words: PPO's rollouts of all
    envs together, SAC-in-JAX's compiled chunks), the steps it will train (whole rounds) and the files it writes."""
    if config.backend == "jax":
        from hjgym.baselines.jax_training import learner_config, train_jax

        settings = learner_config(config)
        return train_jax, settings.round_text, settings.planned_steps, "policy.npz, config.json, updates.csv"
    from hjgym.baselines.training import ALGO_DEFAULTS, train

    trained, rollout = config.steps, None
    if config.algo == "ppo":  # PPO collects whole rollouts of n_steps per env
        steps = int({**ALGO_DEFAULTS["ppo"], **(config.algo_kwargs or {})}["n_steps"]) * config.n_envs
        rollout = f"collects rollouts of {steps:,} steps ({config.n_envs} envs x n_steps)"
        trained = -(-config.steps // steps) * steps
    return train, rollout, trained, "model.zip, config.json, episodes.csv"


def add_parser(sub) -> None:
    """Add the ``train`` subcommand to ``hjgym``'s subparsers."""
    p = sub.add_parser("train", help="train an RL agent (PPO or SAC, in stable-baselines3 or in JAX), optionally "
                                     "under a safety filter",
                       description="Train an agent under a safety filter: stable-baselines3 inside "
                                   "SafetyFilterWrapper (--backend sb3), or PPO / SAC in JAX with the filter inside "
                                   "the compiled loop over vmapped pure JAX environments (--backend jax; not for "
                                   "dubins_physics or dubins_moving). The agent learns from the action it proposed; "
                                   "the filter is part of its environment. Violations (info['cost']) and "
                                   "interventions are recorded (per episode for sb3; per PPO update or SAC chunk for "
                                   "jax).")
    p.add_argument("env", help="an hjgym id (hjgym/DubinsClutter-v0) or dubins, dubins_physics, blimp, rocket")
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo", help="the algorithm")
    p.add_argument("--backend", choices=["sb3", "jax"], default="sb3",
                   help="sb3: stable-baselines3 over SafetyFilterWrapper (the rl extra); jax: PPO or SAC in JAX with "
                        "the filter inside the compiled loop (hjgym.baselines.jax_ppo, jax_sac; no torch)")
    p.add_argument("--filter", default="none",
                   help="none, least_restrictive (lr), smooth_least_restrictive (slr), smooth_blending (sb), "
                        "cbf or reach")
    p.add_argument("--gamma", type=float, default=None, help="smooth blending's gamma")
    p.add_argument("--epsilon", type=float, default=None, help="the filter's switching margin epsilon")
    p.add_argument("--steps", type=int, default=50_000, help="environment steps (all envs together)")
    p.add_argument("--seed", type=int, default=0, help="the training seed")
    p.add_argument("--n-envs", type=int, default=None,
                   help="environments: SB3's DummyVecEnv (default 4) or the jax backend's vmap (default 64 for PPO, "
                        "8 for SAC)")
    p.add_argument("--value-grid", type=grid_shape, default=None,
                   help="grid of the filter's value function, e.g. 41,101,61")
    p.add_argument("--env-kwargs", action=MergeOptions, metavar="JSON|KEY=VALUE",
                   help="keyword arguments for gym.make: a JSON object or KEY=VALUE (repeatable, merged)")
    p.add_argument("--algo-kwargs", action=MergeOptions, metavar="JSON|KEY=VALUE",
                   help="hyperparameters: the SB3 algorithm's, or the jax backend's PPOConfig fields (num_steps, "
                        "epochs, minibatches, learning_rate, ...) or SACConfig fields (gradient_steps, chunk, "
                        "learning_starts, buffer_size, ...): a JSON object or KEY=VALUE (repeatable, merged)")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes to evaluate the final policy on")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=None, help="output folder (default runs/<env>-<algo>-<filter>-s<seed>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
