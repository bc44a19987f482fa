"""DeepReach training: sampling with the time curriculum, one jit-compiled Adam step, and
resumable, atomically written checkpoints.

``train(problem, config)`` runs until ``config.steps`` (or a time limit), writing a checkpoint
every ``config.checkpoint_every`` steps to ``<checkpoint_dir>/<name>-<fingerprint>.ckpt.npz``
(`hjgym._files.atomic_write_bytes`: a reader sees the old file or the whole new one). Called
again with the same problem and config it continues from the last checkpoint; batch i always
uses the key ``fold_in(data_key, i)``, so an interrupted and resumed run computes the same steps
as an uninterrupted one. Runs on jax's default backend (a GPU when jax has one), each batch split
across its local devices (`TrainConfig.devices`; several GPUs, or CPU devices where the process
asked for them: on a 2-core CPU two devices, one chunk at a time each, are faster than one device
with two concurrent chunks, bench/RESULTS.md).
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from hjgym import _files as io
from hjgym._files import read_archive, write_archive
from hjgym.reach.neural.config import TrainConfig, auto_value_scale, preferred_backward_precision
from hjgym.reach.neural.loss import loss_and_grad
from hjgym.reach.neural.network import SineNetwork
from hjgym.reach.neural.problem import NeuralProblem
from hjgym.reach.neural.value_function import NeuralValueFunction
from hjgym.reach.neural.verification import impossible_values

__all__ = ["TrainResult", "checkpoint_path", "fingerprint", "initial_value_function", "load_checkpoint",
           "resolve_config", "train"]

CHECKPOINT_KIND = "neural-checkpoint"


#: states of the training box at which each log block checks for impossible values
_CHECK_SAMPLES = 4096


@dataclass
class TrainResult:
    """What `train` returns: the value function and the run's record."""

    value_function: NeuralValueFunction
    step: int
    finished: bool
    history: np.ndarray = field(repr=False)  # rows (step, loss, earliest sampled t)
    wall_time_s: float = 0.0  # over all sessions of this run
    checkpoint: Path | None = None
    #: rows (step, share of the box with V < min l, share with V > l) at t = 0, logged with the
    #: loss: values no value function of this l can have (`verification.impossible_values`)
    checks: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)


def resolve_config(problem: NeuralProblem, config: TrainConfig) -> TrainConfig:
    """The config with ``value_scale`` filled in (`auto_value_scale` when None) and
    ``backward_precision="auto"`` resolved for this machine (`preferred_backward_precision`):
    what is fingerprinted and recorded is the precision that runs."""
    if config.value_scale is None:
        config = config.replace(value_scale=auto_value_scale(problem))
    if config.backward_precision == "auto":
        config = config.replace(backward_precision=preferred_backward_precision())
    return config


def fingerprint(problem: NeuralProblem, config: TrainConfig) -> str:
    """SHA-256 of everything that determines the trained network (not steps or chunking)."""
    config = resolve_config(problem, config)
    return io.fingerprint({"kind": "neural", "problem": problem.describe(), "config": config.fingerprint_fields()})


def checkpoint_path(directory, problem: NeuralProblem, config: TrainConfig) -> Path:
    return Path(directory) / f"{problem.name}-{fingerprint(problem, config)[:16]}.ckpt.npz"


def _keys(seed: int):
    k_init, k_data = jax.random.split(jax.random.PRNGKey(seed))
    return k_init, k_data


def initial_value_function(problem: NeuralProblem, config: TrainConfig) -> NeuralValueFunction:
    """The untrained value function (SIREN initialisation from the config's seed)."""
    config = resolve_config(problem, config)
    in_dim = 1 + problem.state_dim + len(problem.angle_dims)
    net = SineNetwork.init(_keys(config.seed)[0], in_dim, config.width, config.depth, config.w0)
    return NeuralValueFunction(
        network=net, target=problem.target, lo=jnp.asarray(problem.lo, jnp.float32),
        hi=jnp.asarray(problem.hi, jnp.float32), level=jnp.zeros((), jnp.float32),
        horizon=float(problem.horizon), value_scale=float(config.value_scale), mode=problem.mode,
        form=config.form, angle_dims=tuple(problem.angle_dims))


def _optimizer(config: TrainConfig):
    rate = config.learning_rate
    if config.lr_half_life is not None:
        rate = optax.exponential_decay(rate, transition_steps=config.lr_half_life, decay_rate=0.5)
    adam = optax.adam(rate)
    return adam if config.grad_clip is None else optax.chain(optax.clip_by_global_norm(config.grad_clip), adam)


def curriculum_width(step, config: TrainConfig, horizon: float):
    """How far back from T the times of batch ``step`` reach (0 while pretraining)."""
    progress = jnp.clip((step - config.pretrain_steps + 1) / config.curriculum_steps, 0.0, 1.0)
    return jnp.where(step < config.pretrain_steps, 0.0, progress) * horizon


def sample_batch(key, step, problem: NeuralProblem, config: TrainConfig):
    """(x, t, boundary mask) of batch ``step``: uniform states, curriculum times."""
    kx, kt = jax.random.split(jax.random.fold_in(key, step))
    b, n = config.batch_size, problem.state_dim
    lo, hi = jnp.asarray(problem.lo, jnp.float32), jnp.asarray(problem.hi, jnp.float32)
    x = lo + (hi - lo) * jax.random.uniform(kx, (b, n), jnp.float32)
    width = curriculum_width(step, config, problem.horizon)
    t = problem.horizon - width * jax.random.uniform(kt, (b,), jnp.float32)
    boundary = jnp.arange(b) >= b - config.n_boundary()
    t = jnp.where(boundary, jnp.float32(problem.horizon), t)
    return x, t, boundary


def _batch_gradient(config: TrainConfig):
    """``(vf, dynamics, x, t, boundary) -> (loss, grads)`` for a whole batch: on one device
    `loss_and_grad`, on several each device computes its share's part of the batch's loss and
    gradient (`jax.shard_map`, the batch split along its first axis) and the parts are summed."""
    devices = config.resolved_devices()
    settings = dict(chunk=config.resolved_chunk(), n_boundary=config.n_boundary(), total=config.batch_size,
                    dirichlet_weight=config.dirichlet_weight, backward_precision=config.backward_precision,
                    streams=config.resolved_streams())
    if devices == 1:
        return lambda vf, dynamics, x, t, boundary: loss_and_grad(vf, dynamics, x, t, boundary, **settings)
    mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:devices]), ("batch",))
    replicated, split = jax.sharding.PartitionSpec(), jax.sharding.PartitionSpec("batch")

    def gradient(vf, dynamics, x, t, boundary):
        arrays, static = eqx.partition((vf, dynamics), eqx.is_array)

        def share(arrays, x, t, boundary):
            loss, grads = loss_and_grad(*eqx.combine(arrays, static), x, t, boundary, **settings)
            return jax.lax.psum(loss, "batch"), jax.lax.psum(grads, "batch")

        # check_vma off: the network's hand-written backward (a custom_vjp) returns per-device
        # gradients for replicated weights, which JAX's varying-axis check refuses; the psum
        # above is what makes the results replicated
        return jax.shard_map(share, mesh=mesh, in_specs=(replicated, split, split, split),
                             out_specs=(replicated, replicated), check_vma=False)(arrays, x, t, boundary)

    return gradient


def _make_steps(problem: NeuralProblem, config: TrainConfig, n_steps: int):
    """A jitted function running ``n_steps`` training steps from step index ``start``."""
    optimizer = _optimizer(config)
    gradient = _batch_gradient(config)
    data_key = _keys(config.seed)[1]

    @eqx.filter_jit
    def run(vf, dynamics, opt_state, start):
        def one(carry, i):
            network, opt_state = carry
            x, t, boundary = sample_batch(data_key, i, problem, config)
            loss, grads = gradient(vf.with_network(network), dynamics, x, t, boundary)
            updates, opt_state = optimizer.update(grads, opt_state, network)
            return (eqx.apply_updates(network, updates), opt_state), loss

        (network, opt_state), losses = jax.lax.scan(one, (vf.network, opt_state), start + jnp.arange(n_steps))
        return network, opt_state, losses

    return run


# ---- checkpoints ---------------------------------------------------------------------------------
def _write_checkpoint(path: Path, fp: str, problem, config, network, opt_state, step, history, wall, checks):
    net_leaves = [np.asarray(a) for a in jax.tree.leaves(network)]
    opt_leaves = [np.asarray(a) for a in jax.tree.leaves(opt_state)]
    arrays = {f"net_{i}": a for i, a in enumerate(net_leaves)}
    arrays.update({f"opt_{i}": a for i, a in enumerate(opt_leaves)})
    arrays["history"] = np.asarray(history, np.float64).reshape(-1, 3)
    arrays["checks"] = np.asarray(checks, np.float64).reshape(-1, 3)
    header = {"format": io.FORMAT_VERSION, "kind": CHECKPOINT_KIND, "fingerprint": fp, "problem": problem.name,
              "config": config.describe(), "step": int(step), "wall_time_s": float(wall),
              "n_net": len(net_leaves), "n_opt": len(opt_leaves)}
    write_archive(path, header, arrays)


def load_checkpoint(path, problem: NeuralProblem, config: TrainConfig):
    """(value function, optimizer state, step, history, wall time, checks) from a checkpoint of
    this problem and config (checks: empty for checkpoints written before they were logged);
    raises `ValueFunctionFileError` if it is corrupted or for another one."""
    path = Path(path)
    config = resolve_config(problem, config)
    fp = fingerprint(problem, config)
    # checkpoints written before the header digest existed have none; one that has it is checked
    header, arrays = read_archive(path, CHECKPOINT_KIND, "checkpoint", require_header_digest=False)
    if header.get("fingerprint") != fp:
        raise io.ValueFunctionFileError(f"checkpoint {path} belongs to another problem or config")
    vf = initial_value_function(problem, config)
    opt_state = _optimizer(config).init(vf.network)
    net_leaves, net_def = jax.tree.flatten(vf.network)
    opt_leaves, opt_def = jax.tree.flatten(opt_state)
    if header["n_net"] != len(net_leaves) or header["n_opt"] != len(opt_leaves):
        raise io.ValueFunctionFileError(f"checkpoint {path} does not match the network's structure")
    net = jax.tree.unflatten(net_def, [jnp.asarray(arrays[f"net_{i}"]) for i in range(len(net_leaves))])
    opt_state = jax.tree.unflatten(opt_def, [jnp.asarray(arrays[f"opt_{i}"]) for i in range(len(opt_leaves))])
    checks = arrays["checks"] if "checks" in arrays else np.zeros((0, 3))
    return (vf.with_network(net), opt_state, int(header["step"]), arrays["history"], float(header["wall_time_s"]),
            checks)


# ---- the loop ------------------------------------------------------------------------------------
def train(problem: NeuralProblem, config: TrainConfig | None = None, *, checkpoint_dir=None, resume: bool = True,
          progress: bool = True, time_limit: float | None = None) -> TrainResult:
    """Train (or continue training) a `NeuralValueFunction` for ``problem``.

    Args:
        checkpoint_dir: where checkpoints go (None: no checkpoints, no resuming).
        resume: continue from this problem's and config's checkpoint when there is one.
        progress: a tqdm bar with the loss and the earliest sampled time.
        time_limit: stop (with a checkpoint) once this many seconds have passed; call again to
            continue.
    """
    config = resolve_config(problem, TrainConfig() if config is None else config)
    fp = fingerprint(problem, config)
    ckpt = None if checkpoint_dir is None else checkpoint_path(checkpoint_dir, problem, config)
    vf = initial_value_function(problem, config)
    opt_state = _optimizer(config).init(vf.network)
    step, history, wall_before, checks = 0, np.zeros((0, 3)), 0.0, np.zeros((0, 3))
    if ckpt is not None and resume and ckpt.exists():
        vf, opt_state, step, history, wall_before, checks = load_checkpoint(ckpt, problem, config)
    started = time.perf_counter()
    block = max(1, min(config.log_every, config.checkpoint_every))
    runners: dict[int, object] = {}
    bar = None
    if progress:
        from hjgym._progress import progress_bar

        bar = progress_bar(total=config.steps, initial=min(step, config.steps), desc=f"training {problem.name}",
                           unit="step")
    rows, check_rows, check = [history], [checks], None
    last_ckpt = step
    try:
        while step < config.steps:
            n = min(block, config.steps - step)
            if n not in runners:
                runners[n] = _make_steps(problem, config, n)
            net, opt_state, losses = runners[n](vf, problem.dynamics, opt_state, jnp.int32(step))
            vf = vf.with_network(net)
            losses = np.asarray(losses)
            if not np.all(np.isfinite(losses)):
                raise FloatingPointError(f"training {problem.name}: non-finite loss at steps {step}..{step + n}")
            step += n
            t_min = problem.horizon - float(curriculum_width(step - 1, config, problem.horizon))
            rows.append(np.array([[step, float(losses[-1]), t_min]]))
            check = impossible_values(vf, _CHECK_SAMPLES, seed=config.seed)
            check_rows.append(np.array([[step, check["below_min_l"], check["above_l"]]]))
            if bar is not None:
                bar.update(n)
                bar.set_postfix_str(f"loss={losses[-1]:.4g} t>={t_min:.3f} V<min l {100 * check['below_min_l']:.1f}%")
            elapsed = time.perf_counter() - started
            if ckpt is not None and (step - last_ckpt >= config.checkpoint_every or step >= config.steps):
                _write_checkpoint(ckpt, fp, problem, config, vf.network, opt_state, step,
                                  np.concatenate(rows), wall_before + elapsed, np.concatenate(check_rows))
                last_ckpt = step
            if time_limit is not None and elapsed >= time_limit and step < config.steps:
                break
    finally:
        if bar is not None:
            bar.close()
    wall = wall_before + time.perf_counter() - started
    history, checks = np.concatenate(rows), np.concatenate(check_rows)
    # trained across several devices the weights are replicated on all of them; the value
    # function goes back to the default device, where the filters and environments run
    vf = jax.device_put(vf, jax.local_devices()[0])
    if ckpt is not None and last_ckpt != step:
        _write_checkpoint(ckpt, fp, problem, config, vf.network, opt_state, step, history, wall, checks)
    vf = vf.with_metadata(
        problem=problem.name, fingerprint=fp, config=config.describe(),
        training={"steps": step, "finished": step >= config.steps, "wall_time_s": wall,
                  "final_loss": float(history[-1, 1]) if len(history) else None,
                  "impossible_values": check or impossible_values(vf, _CHECK_SAMPLES, seed=config.seed),
                  "backend": jax.default_backend(), "device": str(jax.devices()[0]),
                  "machine": _machine_line(),
                  "cpu_count": _cpu_count(), "jax": jax.__version__,
                  "network": f"{config.depth} x {config.width} sine, {vf.network.num_parameters()} parameters"})
    return TrainResult(vf, step, step >= config.steps, history, wall, ckpt, checks)




def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def steps_per_second(problem: NeuralProblem, config: TrainConfig, n: int = 5, block: int = 1) -> float:
    """Measured training steps per second (after compilation), for sizing runs."""
    config = resolve_config(problem, config)
    vf = initial_value_function(problem, config)
    opt_state = _optimizer(config).init(vf.network)
    run = _make_steps(problem, config, block)
    net, opt_state, losses = run(vf, problem.dynamics, opt_state, jnp.int32(0))
    jax.block_until_ready(losses)
    t0 = time.perf_counter()
    for i in range(n):
        net, opt_state, losses = run(vf.with_network(net), problem.dynamics, opt_state, jnp.int32(block * (i + 1)))
    jax.block_until_ready(losses)
    return n * block / (time.perf_counter() - t0)


def _machine_line() -> str:
    """The CPU's model name and the architecture, as the run's record states the machine."""
    from hjgym._machine import cpu_model

    return f"{cpu_model()} ({platform.machine()})"
