"""``hjgym train``: a stable-baselines3 agent trained under a safety filter (see `hjgym.baselines.training`).

Parsing the command line loads neither torch nor stable-baselines3; they load when it runs.
"""

from __future__ import annotations

import sys

from hjgym.cli._common import grid_shape
from hjgym.cli._options import MergeOptions

__all__ = ["add_parser", "run"]


def run(args) -> int:
    from hjgym._extras import MissingExtra, require

    try:
        require("rl", "hjgym train")
    except MissingExtra as exc:
        print(f"hjgym train: {exc}", file=sys.stderr)
        return 2
    from hjgym.baselines.training import TrainConfig, resolve_env_id, train, train_command

    try:
        config = TrainConfig(env_id=args.env, algo=args.algo, filter=args.filter, gamma=args.gamma,
                             epsilon=args.epsilon, steps=args.steps, seed=args.seed, n_envs=args.n_envs,
                             env_kwargs=args.env_kwargs, value_grid=args.value_grid, algo_kwargs=args.algo_kwargs,
                             eval_episodes=args.eval_episodes, threads=args.threads)
    except ValueError as exc:
        print(f"hjgym train: {exc}", file=sys.stderr)
        return 2
    short = resolve_env_id(args.env).split("/")[-1].split("-")[0].lower()
    out = args.out or f"runs/{short}-{config.algo}-{config.filter}-s{config.seed}"
    command = train_command(config, out)
    print(f"training {config.algo} on {config.env_id} under filter {config.filter!r} for {config.steps:,} steps "
          f"(seed {config.seed}, {config.n_envs} envs) -> {out}")
    if config.algo == "ppo":  # PPO collects whole rollouts of n_steps per env
        from hjgym.baselines.training import ALGO_DEFAULTS

        rollout = int({**ALGO_DEFAULTS["ppo"], **(config.algo_kwargs or {})}["n_steps"]) * config.n_envs
        total = -(-config.steps // rollout) * rollout
        if total != config.steps:
            print(f"note: PPO collects rollouts of {rollout:,} steps ({config.n_envs} envs x n_steps), so it "
                  f"trains {total:,} steps")
    result = train(config, out, progress=not args.quiet, command=command)
    s = result.summary
    t = s["training"]
    print(f"done in {s['wall_time_s']:.1f} s: {t['episodes']} episodes, {t['violations']:g} violations, "
          f"{t['interventions']} interventions during training")
    for name, ev in s["evaluation"].items():
        print(f"final policy, {name} ({ev['episodes']} episodes): return {ev['mean_return']:.2f} "
              f"+- {ev['std_return']:.2f}, violation rate {ev['violation_rate']:.2f}, "
              f"success rate {ev['success_rate']:.2f}")
    print(f"saved {out}/model.zip, config.json, episodes.csv")
    return 0


def add_parser(sub) -> None:
    """Add the ``train`` subcommand to ``hjgym``'s subparsers."""
    p = sub.add_parser("train", help="train a stable-baselines3 agent (PPO or SAC), optionally under a safety filter",
                       description="Train a stable-baselines3 agent inside SafetyFilterWrapper. The agent learns "
                                   "from the action it proposed; the filter is part of its environment. Violations "
                                   "(info['cost']) and interventions are recorded per episode.")
    p.add_argument("env", help="an hjgym id (hjgym/DubinsClutter-v0) or dubins, dubins_physics, blimp, rocket")
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo", help="the stable-baselines3 algorithm")
    p.add_argument("--filter", default="none",
                   help="none, least_restrictive (lr), smooth_least_restrictive (slr), smooth_blending (sb), "
                        "cbf or reach")
    p.add_argument("--gamma", type=float, default=None, help="smooth blending's gamma")
    p.add_argument("--epsilon", type=float, default=None, help="the filter's switching margin epsilon")
    p.add_argument("--steps", type=int, default=50_000, help="environment steps (all envs together)")
    p.add_argument("--seed", type=int, default=0, help="the training seed")
    p.add_argument("--n-envs", type=int, default=4, help="environments in SB3's DummyVecEnv")
    p.add_argument("--value-grid", type=grid_shape, default=None,
                   help="grid of the filter's value function, e.g. 41,101,61")
    p.add_argument("--env-kwargs", action=MergeOptions, metavar="JSON|KEY=VALUE",
                   help="keyword arguments for gym.make: a JSON object or KEY=VALUE (repeatable, merged)")
    p.add_argument("--algo-kwargs", action=MergeOptions, metavar="JSON|KEY=VALUE",
                   help="hyperparameters for the SB3 algorithm: a JSON object or KEY=VALUE (repeatable, merged)")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes to evaluate the final policy on")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=None, help="output folder (default runs/<env>-<algo>-<filter>-s<seed>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
