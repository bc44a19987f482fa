"""PPO in JAX over vmapped pure JAX environments, the safety filter inside the compiled loop.

One update -- ``num_steps`` steps of ``num_envs`` environments (`hjgym.envs.functional`, filtered by
`hjgym.wrappers.functional.FilteredEnv` or not), GAE, ``epochs`` passes of ``minibatches``
clipped-objective Adam steps -- is one jitted function; `train_ppo` calls it until
``total_steps`` environment steps are taken. The algorithm is PPO with a Gaussian policy of a
state-independent log standard deviation and a separate value network, as stable-baselines3's
``MlpPolicy`` defaults (two tanh layers of 64; orthogonal initialisation; the observation box
mapped onto [-1, 1], as `hjgym.baselines.training` does for SB3).

As in ``hjgym train``, **the agent learns from the action it proposed**: the Gaussian sample is
stored and its log-probability trained on; what the environment receives is that action clipped
into the action box (stable-baselines3 clips too), then filtered. A truncated episode bootstraps
from the value of its last observation (``info["final_obs"]``); a terminated one does not.

Why not a library: rejax (the maintained JAX PPO/SAC over gymnax-style environments) pulls gymnax,
which pins an older Gymnasium than this project's, and tensorflow-probability through distrax;
PPO itself is below two hundred lines on optax and equinox, which hjgym already depends on.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

__all__ = ["POLICY_KIND", "UPDATE_FIELDS", "ActorCritic", "Config", "JaxPolicyController", "PPOConfig", "controller",
           "load_jax_policy", "load_policy", "save_jax_policy", "save_policy", "train", "train_ppo"]

#: the ``kind`` of a saved JAX policy archive
POLICY_KIND = "jax-ppo-policy"

#: the columns of ``hjgym train --backend jax``'s updates.csv: one row per update
UPDATE_FIELDS = ("update", "steps", "violations", "episodes", "successes", "interventions", "mean_return",
                 "policy_loss", "value_loss", "std", "wall_s")


@dataclass
class PPOConfig:
    """PPO's settings: stable-baselines3's PPO defaults but for the batch -- many more environments,
    which a compiled loop makes cheap -- and ``epochs`` = 4 (SB3: 10). Measured on the Dubins arms of
    the training_under_filter board (bench/RESULTS.md, 3 seeds, 100k steps): 4 epochs learn as well
    as 10 or better (final returns -47 / -47 under LR / SB against -51 / -51, the goal reached by one
    seed of three against none) at 2.5 times the throughput (148x SB3's end to end with 256 envs)."""

    total_steps: int = 200_000
    num_envs: int = 64
    num_steps: int = 128  # per environment and update
    epochs: int = 4
    minibatches: int = 8
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0
    seed: int = 0

    def __post_init__(self):
        check_settings(self, ("total_steps", "num_envs", "num_steps", "epochs", "minibatches"),
                       ("learning_rate", "gamma", "gae_lambda", "clip", "ent_coef", "vf_coef", "max_grad_norm",
                        "log_std_init"))
        if (self.num_envs * self.num_steps) % self.minibatches:
            raise ValueError(f"num_envs * num_steps = {self.num_envs * self.num_steps} must be divisible by "
                             f"minibatches = {self.minibatches}")
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1 and self.learning_rate > 0 and self.clip > 0):
            raise ValueError("need 0 < gamma <= 1, 0 <= gae_lambda <= 1, learning_rate > 0 and clip > 0; got "
                             f"{self.gamma}, {self.gae_lambda}, {self.learning_rate}, {self.clip}")
        self.hidden = tuple(int(h) for h in self.hidden)

    @property
    def updates(self) -> int:
        """How many updates ``total_steps`` takes (rounded up to whole rollouts)."""
        return -(-self.total_steps // (self.num_envs * self.num_steps))

    @property
    def round_steps(self) -> int:
        """The environment steps of one update's rollout (one row of the history)."""
        return self.num_envs * self.num_steps

    @property
    def round_text(self) -> str:
        """How the steps come about, in words (the CLI's note)."""
        return f"collects rollouts of {self.round_steps:,} steps ({self.num_envs} envs x num_steps {self.num_steps})"

    @property
    def planned_steps(self) -> int:
        """The environment steps `train_ppo` takes: ``total_steps`` rounded up to whole rollouts."""
        return self.updates * self.round_steps


def check_settings(config, positive_ints, finite_numbers) -> None:
    """A ValueError naming the first of ``positive_ints`` that is not an integer >= 1, or of
    ``finite_numbers`` that is not a finite number (the learners' settings dataclasses)."""
    for name in positive_ints:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer; got {value!r}")
    for name in finite_numbers:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number; got {value!r}")


def _mlp(key, sizes, last_scale):
    """Linear layers with orthogonal initialisation (gain sqrt 2, the last ``last_scale``), zero biases."""
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        gain = last_scale if i == len(sizes) - 2 else math.sqrt(2.0)
        w = jax.nn.initializers.orthogonal(gain)(keys[i], (a, b), jnp.float32)
        layers.append((w, jnp.zeros(b, jnp.float32)))
    return tuple(layers)


def _forward(layers, h, activation=jnp.tanh):
    for w, b in layers[:-1]:
        h = activation(h @ w + b)
    w, b = layers[-1]
    return h @ w + b


class ActorCritic(eqx.Module):
    """The policy N(mean(obs), exp(log_std)^2) and the value V(obs), on observations mapped from
    the box [obs_low, obs_high] onto [-1, 1]."""

    actor: tuple
    critic: tuple
    log_std: jnp.ndarray
    obs_low: jnp.ndarray
    obs_high: jnp.ndarray

    @classmethod
    def init(cls, key, obs_low, obs_high, action_dim: int, hidden=(64, 64), log_std_init: float = 0.0):
        obs_low, obs_high = jnp.asarray(obs_low, jnp.float32), jnp.asarray(obs_high, jnp.float32)
        ka, kc = jax.random.split(key)
        n = obs_low.shape[0]
        return cls(_mlp(ka, [n, *hidden, action_dim], 0.01), _mlp(kc, [n, *hidden, 1], 1.0),
                   jnp.full(action_dim, log_std_init, jnp.float32), obs_low, obs_high)

    def scale(self, obs):
        lo, hi = jax.lax.stop_gradient(self.obs_low), jax.lax.stop_gradient(self.obs_high)  # data, not weights
        return 2.0 * (obs - lo) / (hi - lo) - 1.0

    def mean(self, obs):
        return _forward(self.actor, self.scale(obs))

    def value(self, obs):
        return _forward(self.critic, self.scale(obs))[..., 0]

    def log_prob(self, obs, action):
        z = (action - self.mean(obs)) * jnp.exp(-self.log_std)
        return jnp.sum(-0.5 * z * z - self.log_std - 0.5 * math.log(2 * math.pi), axis=-1)

    def entropy(self):
        return jnp.sum(self.log_std + 0.5 * math.log(2 * math.pi * math.e))


def _metrics_of(trace_cost, trace_done, trace_info, ended_returns):
    sf = trace_info.get("safety_filter")
    return {"violations": jnp.sum(trace_cost > 0), "episodes": jnp.sum(trace_done),
            "successes": jnp.sum(trace_info["is_success"] & trace_done),
            "interventions": jnp.mean(sf["intervened"]) if sf is not None else jnp.float32(0.0),
            "return_sum": jnp.sum(ended_returns)}


def make_update(config: PPOConfig):
    """``update(env, carry) -> (carry, metrics)``: one PPO update (see the module), pure and
    jittable; ``carry = (model, opt_state, env_states, obs, episode_returns, key)``. The env is an
    argument, not a constant of the program: its arrays (a value function's grid) stay data, so
    the compilation is quick and serves every env of the same structure."""
    optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                            optax.adam(config.learning_rate, eps=1e-5))
    n_envs, n_steps = config.num_envs, config.num_steps
    batch = n_envs * n_steps

    def collect(env, model, states, obs, returns, key):
        base = env.env if hasattr(env, "filter") else env
        lo, hi = base.action_low, base.action_high
        step_all = jax.vmap(env.step)

        def body(carry, k):
            states, obs, returns = carry
            ka, ks = jax.random.split(k)
            mean = jax.vmap(model.mean)(obs)
            raw = mean + jnp.exp(model.log_std) * jax.random.normal(ka, mean.shape)
            u_nom = jnp.clip(raw, lo, hi)
            obs2, states2, reward, cost, done, info = step_all(jax.random.split(ks, n_envs), states, u_nom)
            truncated_only = info["truncated"] & ~info["terminated"]
            boot = jnp.where(truncated_only, config.gamma * jax.vmap(model.value)(info["final_obs"]), 0.0)
            returns = returns + reward
            ended = jnp.where(done, returns, 0.0)
            returns = jnp.where(done, 0.0, returns)
            step = {"obs": obs, "raw": raw, "reward": reward + boot, "done": done,
                    "logp": jax.vmap(model.log_prob)(obs, raw), "value": jax.vmap(model.value)(obs)}
            return (states2, obs2, returns), (step, cost, done, info, ended)

        (states, obs, returns), (traj, cost, done, info, ended) = jax.lax.scan(
            body, (states, obs, returns), jax.random.split(key, n_steps))
        return states, obs, returns, traj, _metrics_of(cost, done, info, ended)

    def advantages(model, traj, last_obs):
        last_value = jax.vmap(model.value)(last_obs)

        def body(carry, t):
            gae, next_value = carry
            nonterminal = 1.0 - t["done"].astype(jnp.float32)
            delta = t["reward"] + config.gamma * next_value * nonterminal - t["value"]
            gae = delta + config.gamma * config.gae_lambda * nonterminal * gae
            return (gae, t["value"]), gae

        _, adv = jax.lax.scan(body, (jnp.zeros(n_envs), last_value), traj, reverse=True)
        return adv, adv + traj["value"]

    def loss(model, mb):
        logp = jax.vmap(model.log_prob)(mb["obs"], mb["raw"])
        ratio = jnp.exp(logp - mb["logp"])
        adv = (mb["adv"] - mb["adv"].mean()) / (mb["adv"].std() + 1e-8)
        policy = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - config.clip, 1 + config.clip) * adv))
        value = 0.5 * jnp.mean((jax.vmap(model.value)(mb["obs"]) - mb["target"]) ** 2)
        return policy + config.vf_coef * value - config.ent_coef * model.entropy(), (policy, value)

    grad = eqx.filter_value_and_grad(loss, has_aux=True)

    def update(env, carry):
        model, opt_state, states, obs, returns, key = carry
        key, kc, ke = jax.random.split(key, 3)
        states, obs, returns, traj, metrics = collect(env, model, states, obs, returns, kc)
        adv, target = advantages(model, traj, obs)
        data = {k: v.reshape(batch, *v.shape[2:]) for k, v in {**traj, "adv": adv, "target": target}.items()
                if k not in ("reward", "done", "value")}

        def epoch(carry, k):
            model, opt_state = carry
            order = jax.random.permutation(k, batch).reshape(config.minibatches, -1)

            def minibatch(carry, idx):
                model, opt_state = carry
                (_, (pl, vl)), grads = grad(model, jax.tree_util.tree_map(lambda v: v[idx], data))
                params = eqx.filter(model, eqx.is_inexact_array)
                updates, opt_state = optimizer.update(eqx.filter(grads, eqx.is_inexact_array), opt_state, params)
                model = eqx.apply_updates(model, updates)
                return (model, opt_state), (pl, vl)

            return jax.lax.scan(minibatch, (model, opt_state), order)

        (model, opt_state), (pl, vl) = jax.lax.scan(epoch, (model, opt_state), jax.random.split(ke, config.epochs))
        metrics = {**metrics, "policy_loss": pl.mean(), "value_loss": vl.mean(), "std": jnp.exp(model.log_std).mean()}
        return (model, opt_state, states, obs, returns, key), metrics

    return update, optimizer


def train_ppo(env, config: PPOConfig, *, progress: Callable[[int, dict], None] | None = None):
    """Train on ``env`` (a `FunctionalEnv` or `FilteredEnv`) for ``config.total_steps`` steps.

    Returns ``(model, history)``: the trained `ActorCritic` and one dict of numbers per update
    (``steps`` so far, ``violations`` -- steps with cost 1 --, ``episodes`` ended, ``successes``,
    ``interventions`` -- the share of filtered steps --, ``mean_return`` of the episodes that ended,
    the losses, ``std`` and ``wall_s``). ``progress(update, row)`` is called after each update.
    """
    base = env.env if hasattr(env, "filter") else env
    key = jax.random.key(config.seed)
    k_model, k_reset, key = jax.random.split(key, 3)
    model = ActorCritic.init(k_model, base.obs_low, base.obs_high, base.dynamics.control_dim, config.hidden,
                             config.log_std_init)
    update, optimizer = make_update(config)
    opt_state = optimizer.init(eqx.filter(model, eqx.is_inexact_array))
    obs, states = jax.vmap(env.reset)(jax.random.split(k_reset, config.num_envs))
    carry = (model, opt_state, states, obs, jnp.zeros(config.num_envs), key)
    step = eqx.filter_jit(update)
    history, started = [], time.perf_counter()
    for i in range(config.updates):
        carry, metrics = step(env, carry)
        row = {k: float(v) for k, v in metrics.items()}
        row["mean_return"] = row.pop("return_sum") / row["episodes"] if row["episodes"] else float("nan")
        row["steps"] = (i + 1) * config.num_envs * config.num_steps
        row["wall_s"] = time.perf_counter() - started
        history.append(row)
        if progress is not None:
            progress(i, row)
    return carry[0], history


class JaxPolicyController:
    """A trained `ActorCritic`'s policy as a controller (`hjgym.controllers`): its mean action for
    an observation in physical units, clipped into the action box (deterministic), as float32."""

    def __init__(self, model: ActorCritic, action_low, action_high, name: str = "jax-ppo"):
        self.model = model
        self.low, self.high = np.asarray(action_low, np.float32), np.asarray(action_high, np.float32)
        self.name = name
        self._mean = jax.jit(lambda m, o: m.mean(o))

    def __call__(self, obs):
        mean = np.asarray(self._mean(self.model, jnp.asarray(obs, jnp.float32)))
        return np.clip(mean, self.low, self.high).astype(np.float32)

    def __repr__(self) -> str:
        return f"JaxPolicyController({self.name})"


def save_jax_policy(model: ActorCritic, path, meta: dict) -> Path:
    """Write the model as one archive (`hjgym._files.write_archive`: arrays only, no pickles, a
    checked header with ``meta`` and sha256s, written atomically)."""
    arrays = {"log_std": np.asarray(model.log_std), "obs_low": np.asarray(model.obs_low),
              "obs_high": np.asarray(model.obs_high)}
    for part in ("actor", "critic"):
        for i, (w, b) in enumerate(getattr(model, part)):
            arrays[f"{part}_w{i}"], arrays[f"{part}_b{i}"] = np.asarray(w), np.asarray(b)
    from hjgym._files import FORMAT_VERSION, json_default, write_archive

    header = {"kind": POLICY_KIND, "format": FORMAT_VERSION, "layers": {p: len(getattr(model, p)) for p in
                                                                        ("actor", "critic")},
              "meta": json.loads(json.dumps(meta, default=json_default))}
    return write_archive(path, header, arrays)


def load_jax_policy(path) -> tuple[ActorCritic, dict]:
    """The `ActorCritic` and header of an archive written by `save_jax_policy`, checked
    (`hjgym._files.read_archive`: a ValueError naming the file when it is missing, of another
    kind, damaged, or its layers do not chain)."""
    from hjgym._files import read_archive

    header, arrays = read_archive(path, POLICY_KIND, "JAX policy file")
    try:
        layers = {p: tuple((jnp.asarray(arrays[f"{p}_w{i}"]), jnp.asarray(arrays[f"{p}_b{i}"]))
                           for i in range(int(header["layers"][p]))) for p in ("actor", "critic")}
        model = ActorCritic(layers["actor"], layers["critic"], jnp.asarray(arrays["log_std"]),
                            jnp.asarray(arrays["obs_low"]), jnp.asarray(arrays["obs_high"]))
        jax.eval_shape(model.mean, model.obs_low), jax.eval_shape(model.value, model.obs_low)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"JAX policy file {path} does not hold a policy network: {exc}") from None
    return model, header


def config_dict(config: PPOConfig) -> dict:
    return {**asdict(config), "hidden": list(config.hidden)}


def controller(model: ActorCritic, meta: dict, name: str = "jax-ppo") -> JaxPolicyController:
    """The controller of a trained model, with the action bounds of its file's ``meta``."""
    return JaxPolicyController(model, meta["action_low"], meta["action_high"], name=name)


# the face hjgym.baselines.jax_training uses, the same for every algorithm of the jax backend
Config, train, save_policy, load_policy = PPOConfig, train_ppo, save_jax_policy, load_jax_policy
