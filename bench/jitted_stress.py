"""Filtered episodes by the hundred thousand: the filter inside the jitted loop against a random nominal.

The pure JAX environment (`hjgym.envs.functional`) filtered as the wrappers filter
(`hjgym.wrappers.functional.make_filtered`: sampled-data at dt, the safe level by default) runs
``--episodes`` episodes of ``--steps`` steps (with resets) under a nominal that turns at random,
N(0, 1) clipped to the action box (what early PPO proposes), in one compiled call. It prints the
episodes that collide (before their first reset), the smallest clearance, V at the starts against
the level, and for the first collision the step where V first fell below the level and the trace
around it (value, branch, nominal and applied action).

    python bench/jitted_stress.py [--env dubins] [--grid 21x51x31] [--filter least_restrictive]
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
from hjgym.envs import env_core_class, resolve_env_id
from hjgym.envs.functional import first_episode, rollout
from hjgym.filters import BRANCHES
from hjgym.wrappers.functional import make_filtered


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="dubins")
    ap.add_argument("--grid", default="21x51x31", help="the value function's grid ('default': the problem's)")
    ap.add_argument("--filter", default="least_restrictive")
    ap.add_argument("--episodes", type=int, default=2048)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--level", default="auto", help="the filter's level: 'auto' (the safe level) or a number")
    args = ap.parse_args()
    env_id = resolve_env_id(args.env, hjgym_only=True)
    grid = None if args.grid == "default" else tuple(int(s) for s in args.grid.split("x"))
    vf = hjgym.value_function(env_core_class(env_id).problem_name, grid_shape=grid, out_of_domain="clamp")
    level = args.level if args.level == "auto" else float(args.level)
    env = make_filtered(gym.make(env_id, value_function=vf), args.filter, level=level)
    level = float(getattr(env.filter, "level", 0.0))
    lo, hi = env.env.action_low, env.env.action_high

    def policy(obs, key):
        return jnp.clip(jax.random.normal(key, lo.shape), lo, hi)

    @jax.jit
    def run(env, keys):
        return jax.vmap(lambda k: first_episode(env, policy, k, args.steps))(keys)

    keys = jax.random.split(jax.random.key(args.seed), args.episodes)
    started = time.perf_counter()
    episodes = {k: np.asarray(v) for k, v in run(env, keys).items()}
    x0, hit, clearance = episodes["start"], episodes["collided"], episodes["clearance"]
    wall = time.perf_counter() - started
    v0 = np.asarray(vf.value(jnp.asarray(x0)))
    print(f"# {env_id}, grid {'x'.join(map(str, vf.grid.shape))}, {args.filter} at level {level:.4g}, "
          f"{args.episodes} episodes x {args.steps} steps in {wall:.1f} s (compile included), {cpu_model()}")
    print(f"collided: {int(hit.sum())} of {args.episodes}; min clearance {clearance.min():+.4f} m; "
          f"V at the starts >= {v0.min():.4f} (level {level:.4g})")
    if hit.any():
        i = int(np.flatnonzero(hit)[0])
        k0, k1 = jax.random.split(keys[i])
        _, state = env.reset(k0)
        _, (obs, action, reward, cost, done, info) = jax.jit(
            lambda e, s: rollout(e, policy, k1, s, args.steps))(env, state)
        sf = {k: np.asarray(v) for k, v in info["safety_filter"].items() if v is not None}
        hit_at = int(np.argmax(np.asarray(info["collision"])))
        below = int(np.argmax(sf["value"] < level))
        print(f"episode {i}: starts at V = {v0[i]:.4f}, V < level first at step {below}, collides at step {hit_at}")
        for t in sorted({*range(max(0, below - 2), below + 3), *range(max(0, hit_at - 3), hit_at + 1)}):
            print(f"  step {t:4d}  x {np.asarray(obs[t]).round(4)}  V {sf['value'][t]:+.5f}  "
                  f"{BRANCHES[int(sf['branch'][t])]:>24s}  u_nom {sf['nominal_action'][t].round(3)}  "
                  f"u {sf['action'][t].round(3)}  clearance after {float(info['signed_distance'][t]):+.5f}")


if __name__ == "__main__":
    main()
