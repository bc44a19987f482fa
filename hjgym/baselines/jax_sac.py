"""SAC in JAX over vmapped pure JAX environments, the safety filter inside the compiled loop.

The off-policy learner of ``hjgym train --backend jax --algo sac``: soft actor-critic (Haarnoja et
al. 2018, "Soft Actor-Critic Algorithms and Applications", arXiv:1812.05905) as stable-baselines3's
``SAC`` defaults it -- a tanh-squashed Gaussian actor with a state-dependent standard deviation,
twin Q networks with Polyak-averaged targets (tau 0.005), the entropy coefficient tuned towards
the target entropy -dim(A), two ReLU layers of 256, Adam at 3e-4, batch 256 -- with the replay
buffer held as arrays inside the compiled program.

One iteration steps ``num_envs`` environments (`hjgym.envs.functional`, filtered by
`hjgym.wrappers.functional.FilteredEnv` or not) once, stores the transitions, and takes
``gradient_steps`` gradient steps on batches drawn uniformly from the buffer; ``chunk`` iterations
are one jitted call (``lax.scan``). By default ``gradient_steps`` is ``num_envs``: one gradient
step per environment step, SB3's ``train_freq=1, gradient_steps=1`` ratio. Until
``learning_starts`` steps are stored, actions are drawn uniformly from the action box and nothing
is trained (SB3's warm-up).

As in ``hjgym train``, **the agent learns from the action it proposed**: the buffer holds the
actor's (squashed, in-bounds) action, not the filter's; the environment receives the filtered one.
A terminated episode does not bootstrap; a truncated one bootstraps from its last observation
(``info["final_obs"]``).

Written here, on optax and equinox, for the reason `hjgym.baselines.jax_ppo` gives (rejax, the
maintained JAX SAC, pulls gymnax and its older Gymnasium pin); its module face is the PPO's, which
`hjgym.baselines.jax_training` reads.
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

from hjgym.baselines.jax_ppo import _forward, _metrics_of, _mlp, check_settings

__all__ = ["POLICY_KIND", "UPDATE_FIELDS", "Config", "SACActor", "SACConfig", "SACPolicyController", "controller",
           "load_policy", "load_sac_policy", "save_policy", "save_sac_policy", "train", "train_sac"]

#: the ``kind`` of a saved SAC actor archive
POLICY_KIND = "jax-sac-policy"

#: the columns of ``hjgym train --backend jax --algo sac``'s updates.csv: one row per compiled chunk
#: (the warm-up's chunks have no losses: NaN)
UPDATE_FIELDS = ("update", "steps", "violations", "episodes", "successes", "interventions", "mean_return",
                 "critic_loss", "actor_loss", "ent_coef", "wall_s")

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # stable-baselines3's clamp of the actor's log standard deviation


@dataclass
class SACConfig:
    """SAC's settings: stable-baselines3's SAC defaults (``learning_rate``, ``buffer_size`` as
    ``hjgym train`` sets it, ``batch_size``, ``tau``, ``gamma``, the automatic entropy coefficient
    starting at 1) with ``num_envs`` environments stepped at once and ``gradient_steps`` gradient
    steps per iteration; ``chunk`` iterations make one compiled call."""

    total_steps: int = 100_000
    num_envs: int = 8
    gradient_steps: int | None = None  # per iteration of num_envs environment steps; None: num_envs
    chunk: int = 64  # iterations per compiled call
    learning_starts: int = 1000
    buffer_size: int = 100_000
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    ent_coef_init: float = 1.0
    hidden: tuple[int, ...] = (256, 256)
    seed: int = 0

    def __post_init__(self):
        if self.gradient_steps is None:
            self.gradient_steps = self.num_envs
        check_settings(self, ("total_steps", "num_envs", "gradient_steps", "chunk", "buffer_size", "batch_size"),
                       ("learning_rate", "gamma", "tau", "ent_coef_init"))
        if isinstance(self.learning_starts, bool) or not isinstance(self.learning_starts, int) \
                or self.learning_starts < 0:
            raise ValueError(f"learning_starts must be an integer >= 0; got {self.learning_starts!r}")
        if not (0 < self.gamma <= 1 and 0 < self.tau <= 1 and self.learning_rate > 0 and self.ent_coef_init > 0):
            raise ValueError("need 0 < gamma <= 1, 0 < tau <= 1, learning_rate > 0 and ent_coef_init > 0; got "
                             f"{self.gamma}, {self.tau}, {self.learning_rate}, {self.ent_coef_init}")
        if self.buffer_size < self.num_envs:
            raise ValueError(f"buffer_size = {self.buffer_size} must hold one step of the {self.num_envs} envs")
        self.hidden = tuple(int(h) for h in self.hidden)

    @property
    def round_steps(self) -> int:
        """The environment steps of one compiled chunk (one row of the history)."""
        return self.chunk * self.num_envs

    @property
    def round_text(self) -> str:
        """How the steps come about, in words (the CLI's note)."""
        return (f"runs compiled chunks of {self.round_steps:,} steps ({self.num_envs} envs x chunk {self.chunk}, "
                f"{self.warmup_chunks} of them random actions before learning starts)")

    @property
    def warmup_chunks(self) -> int:
        """Chunks of uniform random actions before learning starts (``learning_starts`` rounded up)."""
        return -(-self.learning_starts // self.round_steps)

    @property
    def chunks(self) -> int:
        """All chunks, the warm-up's included: ``total_steps`` rounded up to whole chunks (and at
        least one learning chunk)."""
        return max(-(-self.total_steps // self.round_steps), self.warmup_chunks + 1)

    @property
    def planned_steps(self) -> int:
        """The environment steps `train_sac` takes."""
        return self.chunks * self.round_steps


def _relu_forward(layers, h):
    return _forward(layers, h, jax.nn.relu)


class SACActor(eqx.Module):
    """The policy: a = low + (tanh(z) + 1) / 2 (high - low), z ~ N(mean(obs), std(obs)^2), on
    observations mapped from the box [obs_low, obs_high] onto [-1, 1]. The network's last layer
    gives the mean and the log standard deviation (clamped to [-20, 2])."""

    layers: tuple
    obs_low: jnp.ndarray
    obs_high: jnp.ndarray
    action_low: jnp.ndarray
    action_high: jnp.ndarray

    @classmethod
    def init(cls, key, obs_low, obs_high, action_low, action_high, hidden=(256, 256)):
        f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        obs_low, obs_high, action_low, action_high = map(f32, (obs_low, obs_high, action_low, action_high))
        m = action_low.shape[0]
        return cls(_mlp(key, [obs_low.shape[0], *hidden, 2 * m], 0.01), obs_low, obs_high, action_low, action_high)

    def scale(self, obs):
        lo, hi = jax.lax.stop_gradient(self.obs_low), jax.lax.stop_gradient(self.obs_high)  # data, not weights
        return 2.0 * (obs - lo) / (hi - lo) - 1.0

    def _head(self, obs):
        out = _relu_forward(self.layers, self.scale(obs))
        m = out.shape[-1] // 2
        return out[..., :m], jnp.clip(out[..., m:], LOG_STD_MIN, LOG_STD_MAX)

    def to_box(self, squashed):
        lo, hi = jax.lax.stop_gradient(self.action_low), jax.lax.stop_gradient(self.action_high)
        return lo + 0.5 * (squashed + 1.0) * (hi - lo)

    def sample(self, obs, key):
        """``(action in the box, its squashed value in [-1, 1], log-probability of the squashed value)``."""
        mean, log_std = self._head(obs)
        z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        squashed = jnp.tanh(z)
        gauss = -0.5 * ((z - mean) * jnp.exp(-log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        logp = jnp.sum(gauss - jnp.log(1.0 - squashed ** 2 + 1e-6), axis=-1)  # SB3's tanh correction
        return self.to_box(squashed), squashed, logp

    def deterministic(self, obs):
        """The mean action tanh(mean(obs)), in the box."""
        return self.to_box(jnp.tanh(self._head(obs)[0]))


class _Critic(eqx.Module):
    """Twin Q networks on (the observation mapped onto [-1, 1] as the actor maps it, squashed action)."""

    q1: tuple
    q2: tuple

    @classmethod
    def init(cls, key, obs_dim: int, action_dim: int, hidden):
        k1, k2 = jax.random.split(key)
        sizes = [obs_dim + action_dim, *hidden, 1]
        return cls(_mlp(k1, sizes, 1.0), _mlp(k2, sizes, 1.0))

    def __call__(self, scaled_obs, squashed):
        h = jnp.concatenate([scaled_obs, squashed], axis=-1)
        return _relu_forward(self.q1, h)[..., 0], _relu_forward(self.q2, h)[..., 0]


class _Learner(eqx.Module):
    actor: SACActor
    critic: _Critic
    log_alpha: jnp.ndarray


def make_sac(config: SACConfig, env):
    """``(init, chunk)`` for ``env`` (a `FunctionalEnv` or `FilteredEnv`), pure and jittable:
    ``init(key) -> carry``; ``chunk(env, carry, learn) -> (carry, metrics)``: ``config.chunk``
    iterations, learning ones or (``learn=False``, static) the warm-up's random actions. The env
    is an argument, not a constant of the program."""
    base = env.env if hasattr(env, "filter") else env
    n_obs, m = int(base.obs_low.shape[0]), int(base.dynamics.control_dim)
    n_envs, cap = config.num_envs, config.buffer_size
    target_entropy = -float(m)
    adam = optax.adam(config.learning_rate)

    def init(key):
        ka, kc, kr, key = jax.random.split(key, 4)
        actor = SACActor.init(ka, base.obs_low, base.obs_high, base.action_low, base.action_high, config.hidden)
        critic = _Critic.init(kc, n_obs, m, config.hidden)
        learner = _Learner(actor, critic, jnp.asarray(math.log(config.ent_coef_init), jnp.float32))
        opt = {"actor": adam.init(eqx.filter(actor, eqx.is_inexact_array)),
               "critic": adam.init(eqx.filter(critic, eqx.is_inexact_array)),
               "alpha": adam.init(learner.log_alpha)}
        buffer = {"obs": jnp.zeros((cap, n_obs), jnp.float32), "action": jnp.zeros((cap, m), jnp.float32),
                  "reward": jnp.zeros(cap, jnp.float32), "next_obs": jnp.zeros((cap, n_obs), jnp.float32),
                  "terminal": jnp.zeros(cap, jnp.float32)}
        obs, states = jax.vmap(env.reset)(jax.random.split(kr, n_envs))
        return {"learner": learner, "target": critic, "opt": opt, "buffer": buffer, "ptr": jnp.int32(0),
                "size": jnp.int32(0), "states": states, "obs": obs, "returns": jnp.zeros(n_envs), "key": key}

    def env_step(env, carry, squashed, k):
        """Step every env with the squashed actions (proposed in [-1, 1]); store the transitions."""
        actor = carry["learner"].actor
        u_nom = actor.to_box(squashed)
        obs2, states2, reward, cost, done, info = jax.vmap(env.step)(jax.random.split(k, n_envs), carry["states"],
                                                                      u_nom)
        b, ptr = carry["buffer"], carry["ptr"]
        rows = (ptr + jnp.arange(n_envs)) % cap
        new = {"obs": carry["obs"], "action": squashed, "reward": reward.astype(jnp.float32),
               "next_obs": info["final_obs"], "terminal": info["terminated"].astype(jnp.float32)}
        buffer = {name: b[name].at[rows].set(new[name]) for name in b}
        returns = carry["returns"] + reward
        ended = jnp.where(done, returns, 0.0)
        carry = {**carry, "buffer": buffer, "ptr": (ptr + n_envs) % cap, "size": jnp.minimum(carry["size"] + n_envs,
                                                                                             cap),
                 "states": states2, "obs": obs2, "returns": jnp.where(done, 0.0, returns)}
        return carry, (cost, done, info, ended)

    def random_iteration(env, carry, _):
        key, ka, ks = jax.random.split(carry["key"], 3)
        squashed = jax.random.uniform(ka, (n_envs, m), jnp.float32, -1.0, 1.0)
        carry, (cost, done, info, ended) = env_step(env, {**carry, "key": key}, squashed, ks)
        return carry, (cost, done, info, ended, jnp.float32(jnp.nan), jnp.float32(jnp.nan))

    def critic_loss(critic, learner, target, batch, key):
        actor = learner.actor
        alpha = jnp.exp(learner.log_alpha)
        keys = jax.random.split(key, batch["obs"].shape[0])
        _, next_a, next_logp = jax.vmap(actor.sample)(batch["next_obs"], keys)
        t1, t2 = target(actor.scale(batch["next_obs"]), next_a)
        soft = jnp.minimum(t1, t2) - alpha * next_logp
        y = jax.lax.stop_gradient(batch["reward"] + config.gamma * (1.0 - batch["terminal"]) * soft)
        q1, q2 = critic(actor.scale(batch["obs"]), batch["action"])
        return 0.5 * (jnp.mean((q1 - y) ** 2) + jnp.mean((q2 - y) ** 2))

    def actor_loss(actor, critic, log_alpha, batch, key):
        keys = jax.random.split(key, batch["obs"].shape[0])
        _, a, logp = jax.vmap(actor.sample)(batch["obs"], keys)
        q1, q2 = critic(actor.scale(batch["obs"]), a)
        alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
        return jnp.mean(alpha * logp - jnp.minimum(q1, q2)), logp

    def gradient_step(carry, key):
        learner, target, opt = carry["learner"], carry["target"], carry["opt"]
        kb, kc, ka = jax.random.split(key, 3)
        idx = jax.random.randint(kb, (config.batch_size,), 0, carry["size"])
        batch = {name: v[idx] for name, v in carry["buffer"].items()}
        closs, cgrad = eqx.filter_value_and_grad(critic_loss)(learner.critic, learner, target, batch, kc)
        cparams = eqx.filter(learner.critic, eqx.is_inexact_array)
        updates, opt_c = adam.update(eqx.filter(cgrad, eqx.is_inexact_array), opt["critic"], cparams)
        critic = eqx.apply_updates(learner.critic, updates)
        (aloss, logp), agrad = eqx.filter_value_and_grad(actor_loss, has_aux=True)(
            learner.actor, critic, learner.log_alpha, batch, ka)
        aparams = eqx.filter(learner.actor, eqx.is_inexact_array)
        updates, opt_a = adam.update(eqx.filter(agrad, eqx.is_inexact_array), opt["actor"], aparams)
        actor = eqx.apply_updates(learner.actor, updates)
        entropy_gap = jax.lax.stop_gradient(jnp.mean(logp) + target_entropy)
        alpha_grad = -entropy_gap  # d/d(log alpha) of -log_alpha * (logp + target_entropy)
        updates, opt_al = adam.update(alpha_grad, opt["alpha"], learner.log_alpha)
        log_alpha = learner.log_alpha + updates
        target = jax.tree_util.tree_map(lambda t, c: (1.0 - config.tau) * t + config.tau * c, target, critic)
        carry = {**carry, "learner": _Learner(actor, critic, log_alpha), "target": target,
                 "opt": {"actor": opt_a, "critic": opt_c, "alpha": opt_al}}
        return carry, (closs, aloss)

    def iteration(env, carry, _):
        key, ka, ks, kg = jax.random.split(carry["key"], 4)
        actor = carry["learner"].actor
        _, squashed, _ = jax.vmap(actor.sample)(carry["obs"], jax.random.split(ka, n_envs))
        carry, (cost, done, info, ended) = env_step(env, {**carry, "key": key}, squashed, ks)
        carry, (closs, aloss) = jax.lax.scan(gradient_step, carry, jax.random.split(kg, config.gradient_steps))
        return carry, (cost, done, info, ended, closs.mean(), aloss.mean())

    def chunk(env, carry, learn: bool):
        body = iteration if learn else random_iteration
        carry, (cost, done, info, ended, closs, aloss) = jax.lax.scan(
            lambda c, x: body(env, c, x), carry, None, length=config.chunk)
        metrics = {**_metrics_of(cost, done, info, ended), "critic_loss": closs.mean(), "actor_loss": aloss.mean(),
                   "ent_coef": jnp.exp(carry["learner"].log_alpha)}
        return carry, metrics

    return init, chunk


def train_sac(env, config: SACConfig, *, progress: Callable[[int, dict], None] | None = None):
    """Train on ``env`` (a `FunctionalEnv` or `FilteredEnv`) for at least ``config.total_steps`` steps.

    Returns ``(actor, history)``: the trained `SACActor` and one dict of numbers per compiled chunk
    (``steps`` so far, ``violations`` -- steps with cost 1 --, ``episodes`` ended, ``successes``,
    ``interventions`` -- the share of filtered steps --, ``mean_return`` of the episodes that ended,
    ``critic_loss``, ``actor_loss`` -- NaN in the warm-up's rows --, ``ent_coef`` and ``wall_s``).
    ``progress(i, row)`` after each chunk.
    """
    init, chunk = make_sac(config, env)
    carry = eqx.filter_jit(init)(jax.random.key(config.seed))
    step = eqx.filter_jit(chunk)
    history, started = [], time.perf_counter()
    for i in range(config.chunks):
        carry, metrics = step(env, carry, i >= config.warmup_chunks)
        row = {k: float(v) for k, v in metrics.items()}
        row["mean_return"] = row.pop("return_sum") / row["episodes"] if row["episodes"] else float("nan")
        row["steps"] = (i + 1) * config.round_steps
        row["wall_s"] = time.perf_counter() - started
        history.append(row)
        if progress is not None:
            progress(i, row)
    return carry["learner"].actor, history


class SACPolicyController:
    """A trained `SACActor`'s deterministic policy (tanh of its mean, in the action box) as a
    controller (`hjgym.controllers`) for observations in physical units, as float32."""

    def __init__(self, actor: SACActor, name: str = "jax-sac"):
        self.actor = actor
        self.name = name
        self._act = jax.jit(lambda a, o: a.deterministic(o))

    def __call__(self, obs):
        return np.asarray(self._act(self.actor, jnp.asarray(obs, jnp.float32)), np.float32)

    def __repr__(self) -> str:
        return f"SACPolicyController({self.name})"


def save_sac_policy(actor: SACActor, path, meta: dict) -> Path:
    """Write the actor as one archive (`hjgym._files.write_archive`: arrays only, no pickles, a
    checked header with ``meta`` and sha256s, written atomically)."""
    from hjgym._files import FORMAT_VERSION, json_default, write_archive

    arrays = {name: np.asarray(getattr(actor, name)) for name in ("obs_low", "obs_high", "action_low", "action_high")}
    for i, (w, b) in enumerate(actor.layers):
        arrays[f"w{i}"], arrays[f"b{i}"] = np.asarray(w), np.asarray(b)
    header = {"kind": POLICY_KIND, "format": FORMAT_VERSION, "layers": len(actor.layers),
              "meta": json.loads(json.dumps(meta, default=json_default))}
    return write_archive(path, header, arrays)


def load_sac_policy(path) -> tuple[SACActor, dict]:
    """The `SACActor` and header of an archive written by `save_sac_policy`, checked (a ValueError
    naming the file when it is missing, of another kind, damaged, or its layers do not chain)."""
    from hjgym._files import read_archive

    header, arrays = read_archive(path, POLICY_KIND, "JAX SAC policy file")
    try:
        layers = tuple((jnp.asarray(arrays[f"w{i}"]), jnp.asarray(arrays[f"b{i}"]))
                       for i in range(int(header["layers"])))
        bounds = (jnp.asarray(arrays[k]) for k in ("obs_low", "obs_high", "action_low", "action_high"))
        actor = SACActor(layers, *bounds)
        out = jax.eval_shape(actor.deterministic, actor.obs_low)
        if out.shape != actor.action_low.shape:
            raise ValueError(f"the network gives actions of shape {out.shape}, the bounds {actor.action_low.shape}")
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"JAX SAC policy file {path} does not hold a policy network: {exc}") from None
    return actor, header


def config_dict(config: SACConfig) -> dict:
    return {**asdict(config), "hidden": list(config.hidden)}


def controller(actor: SACActor, meta: dict | None = None, name: str = "jax-sac") -> SACPolicyController:
    """The controller of a trained actor (its action bounds are its own; ``meta`` is not needed)."""
    return SACPolicyController(actor, name=name)


# the face hjgym.baselines.jax_training uses, the same for every algorithm of the jax backend
Config, train, save_policy, load_policy = SACConfig, train_sac, save_sac_policy, load_sac_policy
