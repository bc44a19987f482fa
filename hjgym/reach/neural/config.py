"""`TrainConfig`: the network, loss and optimisation settings of a DeepReach training run."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import jax
import jax.numpy as jnp
import numpy as np

from hjgym.reach.neural.network import PRECISIONS
from hjgym.reach.neural.value_function import FORMS

__all__ = ["CPU_CHUNK", "CPU_DEVICE_CHUNK_ACTIVATIONS", "CPU_STREAMS", "TrainConfig", "auto_value_scale",
           "preferred_backward_precision"]

#: the default chunk size and number of concurrent chunks on a single CPU device (the fastest in
#: bench/neural.py's sweep, bench/RESULTS.md)
CPU_CHUNK = 2048
CPU_STREAMS = 2
#: with the batch split across several CPU devices (which run side by side, one chunk at a time
#: each), a chunk holds this many activations per layer, width x states (512 KB in float32):
#: 1024 states at width 128, 512 at 256, 256 at 512 (the fastest at each width, bench/RESULTS.md)
CPU_DEVICE_CHUNK_ACTIVATIONS = 131072

#: fields that change how fast a run goes or how it is recorded, not what it computes
_NOT_FINGERPRINTED = ("steps", "chunk_size", "streams", "devices", "checkpoint_every", "log_every")
#: fields added after weights were shipped: fingerprinted only away from their default, so
#: existing files and checkpoints keep their fingerprints
_LATER_FIELDS = {"backward_precision": "float32", "lr_half_life": None}


@dataclass(frozen=True)
class TrainConfig:
    """Settings of a training run (DeepReach's defaults where it has them).

    Network: ``depth`` sine layers of ``width`` units, SIREN frequency ``w0``; ``form`` is
    ``"exact"`` (V = l + (T - t) s NN) or ``"additive"`` (V = l + s NN with a boundary loss of
    weight ``dirichlet_weight``); ``value_scale`` is s (None: `auto_value_scale`).

    Samples: ``batch_size`` states uniform in the domain per step; times uniform in
    [T - w, T], the curriculum width w = 0 for ``pretrain_steps``, then growing linearly to T
    over ``curriculum_steps``, then T. ``boundary_fraction`` of every batch sits at t = T
    (DeepReach's source samples).

    Optimisation: optax Adam, ``learning_rate``, halved every ``lr_half_life`` steps (None: held
    constant; a schedule in steps taken, not in ``steps``, so a run resumed with more steps goes
    on down the same curve), optional global-norm ``grad_clip``;
    ``backward_precision`` ``"bfloat16"`` runs the backward pass's matmuls on bfloat16 operands
    (float32 accumulation; loss and forward pass float32), faster where the hardware has bfloat16
    matrix units (this CPU's AMX; GPU tensor cores); ``steps``
    in all (pretraining included); ``seed`` fixes the initialisation and every batch (batch i
    uses the key fold_in(seed's data key, i), so a resumed run sees the same batches).

    ``devices`` (how many of the default backend's local devices each batch is split across,
    data-parallel; None: all of them, on a CPU at most one per CPU_CHUNK states; a process has
    one CPU device unless it asks for more before its first JAX computation,
    ``jax.config.update("jax_num_cpu_devices", n)``, as ``hjgym train-value`` does; importing
    hjgym does not start JAX), ``chunk_size`` (per device; None: on a CPU, CPU_CHUNK on one
    device, CPU_DEVICE_CHUNK_ACTIVATIONS / width on several; the device's whole share
    elsewhere), ``streams`` (chunks computed side by side per device, None: CPU_STREAMS on a
    single CPU device, else 1), ``checkpoint_every`` and ``log_every`` only change speed and
    records; they and ``steps`` are left out of the fingerprint, so a run can
    be resumed with more steps, another chunk size or on other devices (the gradient is the same
    sum in another order).
    """

    width: int = 128
    depth: int = 3
    w0: float = 30.0
    form: str = "exact"
    value_scale: float | None = None
    batch_size: int = 16384
    learning_rate: float = 2e-5
    grad_clip: float | None = None
    lr_half_life: int | None = None
    backward_precision: str = "float32"
    pretrain_steps: int = 1000
    curriculum_steps: int = 10000
    steps: int = 12000
    boundary_fraction: float = 0.05
    dirichlet_weight: float = 1.0
    seed: int = 0
    chunk_size: int | None = None
    streams: int | None = None
    devices: int | None = None
    checkpoint_every: int = 500
    log_every: int = 50

    def __post_init__(self):
        if self.form not in FORMS:
            raise ValueError(f"unknown form {self.form!r}; expected one of {FORMS}")
        if self.backward_precision not in (*PRECISIONS, "auto"):
            raise ValueError(f"unknown backward precision {self.backward_precision!r}; expected one of "
                             f"{(*PRECISIONS, 'auto')}")
        for name in ("streams", "devices", "chunk_size"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1 or None; got {getattr(self, name)}")
        for name in ("width", "depth", "batch_size", "steps", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1; got {getattr(self, name)}")
        if self.pretrain_steps < 0 or self.curriculum_steps < 1:
            raise ValueError("pretrain_steps must be >= 0 and curriculum_steps >= 1")
        if not 0.0 <= self.boundary_fraction < 1.0:
            raise ValueError(f"boundary_fraction must be in [0, 1); got {self.boundary_fraction}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0; got {self.learning_rate}")
        if self.lr_half_life is not None and self.lr_half_life < 1:
            raise ValueError(f"lr_half_life must be >= 1 or None; got {self.lr_half_life}")
        if self.value_scale is not None and not self.value_scale > 0:
            raise ValueError(f"value_scale must be > 0; got {self.value_scale}")

    def replace(self, **changes) -> TrainConfig:
        return replace(self, **changes)

    def describe(self) -> dict:
        return asdict(self)

    def fingerprint_fields(self) -> dict:
        return {k: v for k, v in asdict(self).items()
                if k not in _NOT_FINGERPRINTED and not (k in _LATER_FIELDS and v == _LATER_FIELDS[k])}

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def resolved_devices(self) -> int:
        """How many local devices share each batch: the largest divisor of the batch <= the
        requested number (None: all the default backend's local devices, on a CPU no more than
        leave each device CPU_CHUNK states)."""
        available = jax.local_device_count()
        want = self.devices
        if want is None:
            want = min(available, max(1, self.batch_size // CPU_CHUNK)) if jax.default_backend() == "cpu" else available
        if want > available:
            raise ValueError(f"TrainConfig.devices = {want}, but jax has {available} local "
                             f"{jax.default_backend()} device(s)")
        return _largest_divisor(self.batch_size, want)

    def resolved_chunk(self) -> int:
        """The chunk size that divides each device's share of the batch (the largest divisor <=
        the requested one)."""
        devices = self.resolved_devices()
        share = self.batch_size // devices
        want = self.chunk_size
        if want is None and jax.default_backend() == "cpu":
            want = CPU_CHUNK if devices == 1 else max(1, CPU_DEVICE_CHUNK_ACTIVATIONS // self.width)
        elif want is None:
            want = share
        return _largest_divisor(share, want)

    def resolved_streams(self) -> int:
        """How many chunks run side by side on each device (the largest divisor of the device's
        chunk count <= the requested one)."""
        devices = self.resolved_devices()
        want = self.streams
        if want is None:
            want = CPU_STREAMS if jax.default_backend() == "cpu" and devices == 1 else 1
        return _largest_divisor(self.batch_size // devices // self.resolved_chunk(), want)

    def n_boundary(self) -> int:
        return int(round(self.boundary_fraction * self.batch_size))


def _largest_divisor(n: int, want) -> int:
    want = max(1, min(int(want), n))
    while n % want:
        want -= 1
    return want


def preferred_backward_precision() -> str:
    """What ``backward_precision="auto"`` resolves to: ``"bfloat16"`` where the hardware has
    bfloat16 matrix units (a GPU or TPU backend; a CPU with AMX), else ``"float32"``.

    On a CPU with AMX the bfloat16 backward trains as well as float32 and faster; without AMX it
    is slower than float32 (bench/neural.py, bench/RESULTS.md).
    """
    from hjgym._machine import cpu_flags

    if jax.default_backend() != "cpu":
        return "bfloat16"
    return "bfloat16" if "amx_bf16" in cpu_flags() else "float32"


def auto_value_scale(problem, n: int = 4096, seed: int = 12345) -> float:
    """A value scale s from the problem: the mean |H(x, grad l(x))| over uniform states, the
    rate at which V leaves l at t = T, so that the network's output is of order 1.

    Rounded to 3 significant digits: s enters the training fingerprint (it keys checkpoints), and
    a float32 mean over 4096 states can move by an ulp between CPUs, which would make another
    machine start a run from scratch
    instead of resuming it. A shipped preset pins its own s (`hjgym.problems.neural`)."""
    key = jax.random.PRNGKey(seed)
    lo, hi = jnp.asarray(problem.lo, jnp.float32), jnp.asarray(problem.hi, jnp.float32)
    x = lo + (hi - lo) * jax.random.uniform(key, (n, problem.state_dim))
    grads = jax.vmap(jax.grad(problem.target))(x)
    ham = jax.vmap(lambda xi, pi: problem.dynamics.hamiltonian(xi, pi, problem.mode))(x, grads)
    scale = float(np.mean(np.abs(np.asarray(ham, np.float64))))
    return float(f"{scale:.3g}") if scale > 0 else 1.0
