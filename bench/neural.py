"""DeepReach training-step speed: hjgym's JAX step against an equivalent PyTorch loop.

Both train the same network (sine MLP, SIREN initialisation, the same initial weights), on the
same problem (the paper's 6D rocket, liveness, exact boundary form V = l + (T - t) s NN, inputs
(2t/T - 1, normalised state with theta as sin/cos)), with the same loss (mean |min(D_t V + H,
l - V)| with the rocket's box-control Hamiltonian), batch and Adam settings. The PyTorch loop is
written the way DeepReach writes it: the input gradient from ``torch.autograd.grad(...,
create_graph=True)``, then ``loss.backward()``. Before timing, both losses are evaluated on
one batch and must agree.

The machine is shared, so the variants run interleaved in rounds (a few steps of each per
round); the table reports the median milliseconds per step over rounds and the median over
rounds of each round's time ratio against PyTorch. Each library runs its steps as its training
loop does: PyTorch one eager step at a time (DeepReach's loop), the package's JAX steps a
round's steps in one compiled call (`hjgym.reach.neural.train` runs 50 per call; one step per
call measured 4-6% slower, the cost of dispatching it from Python).

    python bench/neural.py                       # 3 x 128, batch 16384, all variants
    python bench/neural.py --width 256 --rounds 5
    python bench/neural.py --quick               # small sizes, a few seconds
    python bench/neural.py --variants hjgym,torch --save /tmp/neural_results.md  # then merge into bench/RESULTS.md
    python bench/neural.py --grid                # DeepReach vs the grid solver, Dubins, 101^3
    python bench/neural.py --grid --backward-precision bfloat16   # the same trained with bfloat16

JAX variants: ``hjgym`` (the package's step: fused value/input-gradient pass with a
hand-written backward, polynomial sine, batch in cache-sized chunks, split across the process's
CPU devices, one per core by default: ``--cpu-devices``), ``hjgym-bf16`` (the same
with ``backward_precision="bfloat16"``: the backward pass's matmuls on bfloat16 operands with
float32 accumulation; loss and forward pass float32), ``hjgym-1device`` (float32 on one device,
two chunks side by side: the step before the device split), ``fused-unchunked``
(the same without chunks), ``autodiff-fastsin`` (vmap(value_and_grad) of the network with the
polynomial sine), ``autodiff`` (vmap(value_and_grad) with jnp.sin: the straightforward JAX
formulation).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hjgym.problems.neural import rocket  # noqa: E402
from hjgym.reach.neural import TrainConfig, initial_value_function  # noqa: E402
from hjgym.reach.neural import training as tr  # noqa: E402

VARIANTS = ("hjgym", "hjgym-bf16", "hjgym-1device", "fused-unchunked", "autodiff-fastsin", "autodiff", "torch",
            "torch-1t", "torch-bf16")


# ---- JAX variants ------------------------------------------------------------------------------
def _autodiff_runner(problem, config, use_jnp_sin: bool):
    """The straightforward formulation: V(x, t) of one state, vmap(value_and_grad) over the batch."""
    import equinox as eqx
    import optax

    from hjgym._math import sincos

    opt = optax.adam(config.learning_rate)
    data_key = tr._keys(config.seed)[1]
    sin = jnp.sin if use_jnp_sin else (lambda a: sincos(a)[0])

    def value(network, vf, x, t):
        h = vf.encode(x, t)
        for w, b in zip(network.weights[:-1], network.biases[:-1], strict=True):
            h = sin(network.w0 * (w @ h + b))
        o = network.weights[-1][0] @ h + network.biases[-1][0]
        return vf.target(x) + (vf.horizon - t) * vf.value_scale * o

    def loss_fn(network, vf, dynamics, x, t):
        vg = jax.value_and_grad(lambda xi, ti: value(network, vf, xi, ti), argnums=(0, 1))
        v, (dv_dx, dv_dt) = jax.vmap(vg)(x, t)
        l_val = jax.vmap(vf.target)(x)
        ham = jax.vmap(lambda xi, pi: dynamics.hamiltonian(xi, pi, vf.mode))(x, dv_dx)
        return jnp.mean(jnp.abs(jnp.minimum(dv_dt + ham, l_val - v)))

    @eqx.filter_jit
    def run(vf, dynamics, opt_state, start):
        x, t, _ = tr.sample_batch(data_key, start, problem, config)
        loss, grads = jax.value_and_grad(loss_fn)(vf.network, vf, dynamics, x, t)
        updates, opt_state = opt.update(grads, opt_state, vf.network)
        return eqx.apply_updates(vf.network, updates), opt_state, loss[None]

    return run, opt


class JaxVariant:
    """A JAX variant. The package's steps (hjgym, hjgym-bf16, fused-unchunked) run ``block``
    steps per call of one compiled function, as `hjgym.reach.neural.train` runs them (it runs
    ``min(log_every, checkpoint_every)`` = 50 steps per call); the autodiff variants one step per
    call (at 0.5 s a step, the call overhead is noise)."""

    def __init__(self, name, problem, config, block: int = 1):
        self.name = name
        self.problem = problem
        cfg = config.replace(chunk_size=config.batch_size) if name == "fused-unchunked" else config
        if name == "hjgym-bf16":
            cfg = config.replace(backward_precision="bfloat16")
        if name == "hjgym-1device":
            cfg = config.replace(devices=1)
        if name in ("hjgym", "hjgym-bf16", "hjgym-1device", "fused-unchunked"):
            self.block = block
            self.run = tr._make_steps(problem, cfg, block)
            opt = tr._optimizer(cfg)
        else:
            self.block = 1
            self.run, opt = _autodiff_runner(problem, cfg, use_jnp_sin=(name == "autodiff"))
        self.vf = initial_value_function(problem, cfg)
        self.opt_state = opt.init(self.vf.network)
        self.i = 0
        self.call()  # compile
        jax.block_until_ready(self.vf.network.weights[0])

    def call(self):
        """``self.block`` steps in one call."""
        net, self.opt_state, loss = self.run(self.vf, self.problem.dynamics, self.opt_state, jnp.int32(self.i))
        self.vf = self.vf.with_network(net)
        self.i += self.block
        return loss

    def steps(self, n):
        if n % self.block:
            raise ValueError(f"{self.name}: {n} steps are not a whole number of calls of {self.block} steps")
        for _ in range(n // self.block):
            loss = self.call()
        jax.block_until_ready(loss)


# ---- the PyTorch loop ----------------------------------------------------------------------------
class TorchVariant:
    """The PyTorch loop; ``threads`` intra-op threads (set on every call: one process runs the
    2-thread and the 1-thread variants in turn)."""

    def __init__(self, problem, config, threads: int, name: str = "torch", autocast: bool = False):
        import torch

        self.name, self.threads, self.autocast = name, threads, autocast
        torch.set_num_threads(threads)
        self.torch = torch
        vf = initial_value_function(problem, config)
        self.T, self.s, self.w0 = float(vf.horizon), float(vf.value_scale), float(vf.network.w0)
        self.lo = torch.tensor(problem.lo)
        self.hi = torch.tensor(problem.hi)
        self.b = config.batch_size
        layers = []
        for w, b in zip(vf.network.weights, vf.network.biases, strict=True):
            lin = torch.nn.Linear(w.shape[1], w.shape[0])
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(np.asarray(w)))
                lin.bias.copy_(torch.from_numpy(np.asarray(b)))
            layers.append(lin)
        self.layers = torch.nn.ModuleList(layers)
        self.opt = torch.optim.Adam(self.layers.parameters(), lr=config.learning_rate)
        self.gen = torch.Generator().manual_seed(config.seed)

    def net(self, z):
        h = z
        for lin in self.layers[:-1]:
            h = self.torch.sin(self.w0 * lin(h))
        return self.layers[-1](h)[:, 0]

    def encode(self, x, t):
        torch = self.torch
        c, half = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        n = (x - c) / half
        return torch.stack([2 * t / self.T - 1, n[:, 0], n[:, 1], torch.sin(x[:, 2]), torch.cos(x[:, 2]),
                            n[:, 3], n[:, 4], n[:, 5]], dim=-1)

    def loss(self, x, t):
        torch = self.torch
        x = x.clone().requires_grad_(True)
        t = t.clone().requires_grad_(True)
        l_val = torch.maximum(torch.maximum(x[:, 0].abs() - 20, x[:, 1] - 20), -x[:, 1])
        v = l_val + (self.T - t) * self.s * self.net(self.encode(x, t))
        dv_dx, dv_dt = torch.autograd.grad(v.sum(), (x, t), create_graph=True)
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        c1 = dv_dx[:, 3] * c + dv_dx[:, 4] * s + 0.3 * dv_dx[:, 5]
        c2 = -dv_dx[:, 3] * s + dv_dx[:, 4] * c
        drift = dv_dx[:, 0] * x[:, 3] + dv_dx[:, 1] * x[:, 4] + dv_dx[:, 2] * x[:, 5] - 9.81 * dv_dx[:, 4]
        ham = drift - 250.0 * (c1.abs() + c2.abs())  # liveness: min over the box
        return torch.minimum(dv_dt + ham, l_val.detach() - v).abs().mean()

    def sample(self):
        torch = self.torch
        x = self.lo + (self.hi - self.lo) * torch.rand(self.b, 6, generator=self.gen)
        t = self.T * torch.rand(self.b, generator=self.gen)
        return x, t

    def steps(self, n):
        import contextlib

        self.torch.set_num_threads(self.threads)
        for _ in range(n):
            x, t = self.sample()
            # torch-bf16: PyTorch's own mixed precision (every matmul, forward and backward, on
            # bfloat16 operands: oneDNN's AMX kernels on this CPU)
            with (self.torch.autocast("cpu", dtype=self.torch.bfloat16) if self.autocast
                  else contextlib.nullcontext()):
                loss = self.loss(x, t)
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()


def check_same_loss(problem, config, torch_variant) -> tuple[float, float]:
    """Both losses on one batch from the same initial weights."""
    import torch

    from hjgym.reach.neural.loss import hji_residual

    vf = initial_value_function(problem, config)
    x, t, _ = tr.sample_batch(jax.random.PRNGKey(7), 0, problem, config.replace(pretrain_steps=0, curriculum_steps=1))
    r, _ = hji_residual(vf, problem.dynamics, x, t)
    jax_loss = float(jnp.mean(jnp.abs(r)))
    torch_loss = float(torch_variant.loss(torch.from_numpy(np.asarray(x)), torch.from_numpy(np.asarray(t))))
    return jax_loss, torch_loss


def grid_comparison(args) -> str:
    """Train on the Dubins-avoid-a-disk problem and compare with a 101^3 WENO5 grid solution."""
    from hjgym.problems.neural import dubins_disk
    from hjgym.reach import Grid, solve
    from hjgym.reach.neural import train
    from hjgym.reach.neural.compare import compare_with_grid

    problem = dubins_disk()
    n = args.grid_nodes
    t0 = time.perf_counter()
    gvf = solve(problem.dynamics, Grid(problem.lo, problem.hi, (n, n, n), periodic_dims=(2,)), problem.target,
                problem.horizon, problem.mode, times=2, progress=False)
    solve_s = time.perf_counter() - t0
    config = TrainConfig(width=args.width, depth=args.depth, batch_size=args.batch, steps=args.grid_steps,
                         pretrain_steps=args.grid_steps // 20, curriculum_steps=args.grid_steps * 6 // 10,
                         learning_rate=args.lr, log_every=250, checkpoint_every=10 ** 9,
                         backward_precision=args.backward_precision)
    result = train(problem, config, progress=True)
    m = compare_with_grid(result.value_function, gvf)
    text = (f"Dubins avoid (speed 0.6, turn rate 1.1, disk radius 0.25, T = 1 s), grid {n}^3 WENO5/RK3 "
            f"({solve_s:.0f} s) vs {args.depth} x {args.width} sine network, batch {args.batch}, "
            f"{args.grid_steps} steps, lr {args.lr}, {args.backward_precision} backward "
            f"({result.wall_time_s:.0f} s):\n\n"
            f"| BRT IoU | mean abs V err | RMS | max | mean err within {m['band']:.3f} of the boundary "
            f"| BRT fraction neural / grid |\n|---|---|---|---|---|---|\n"
            f"| {m['iou']:.4f} | {m['mae']:.4f} | {m['rmse']:.4f} | {m['max_abs']:.3f} | {m['band_mae']:.4f} "
            f"| {m['brt_fraction_neural']:.4f} / {m['brt_fraction_grid']:.4f} |")
    print(text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--depth", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--steps-per-round", type=int, default=6,
                    help="steps per variant per round (the package's JAX steps run them in one compiled call)")
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--cpu-devices", type=int, default=len(os.sched_getaffinity(0)),
                    help="CPU devices for JAX (default: one per core)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--quick", action="store_true", help="width 64, batch 4096, 3 rounds")
    ap.add_argument("--save", default=None, help="append a markdown table to this file")
    ap.add_argument("--grid", action="store_true", help="run the grid comparison instead (Dubins, 101^3)")
    ap.add_argument("--grid-nodes", type=int, default=101)
    ap.add_argument("--grid-steps", type=int, default=4000)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--backward-precision", default="float32", choices=["float32", "bfloat16"],
                    help="--grid: the training's backward precision")
    args = ap.parse_args(argv)
    # one CPU device per core, set before anything runs JAX (importing hjgym does not): the
    # package's step splits each batch across them (TrainConfig.devices), as `hjgym train-value` does
    jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    if args.grid:
        if args.width == 128 and args.batch == 16384:
            args.batch = 8192
        text = grid_comparison(args)
        if args.save:
            with open(args.save, "a") as f:
                f.write(f"\n### DeepReach vs grid ({time.strftime('%Y-%m-%d %H:%M')})\n\n{text}\n")
        return 0
    if args.quick:
        args.width, args.batch, args.rounds = 64, 4096, 3
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variants {bad}; expected some of {list(VARIANTS)}")
    problem = rocket()
    config = TrainConfig(width=args.width, depth=args.depth, batch_size=args.batch, pretrain_steps=0,
                         curriculum_steps=1)
    config = tr.resolve_config(problem, config)
    print(f"rocket 6D, {args.depth} x {args.width} sine MLP, batch {args.batch}, {args.threads} threads, "
          f"jax {jax.__version__} ({jax.default_backend()}), batch split across {config.resolved_devices()} "
          f"device(s), chunk {config.resolved_chunk()} x {config.resolved_streams()} stream(s)")
    variants = []
    for name in names:
        if name.startswith("torch"):
            tv = TorchVariant(problem, config, 1 if name == "torch-1t" else args.threads, name,
                              autocast=name == "torch-bf16")
            jl, tl = check_same_loss(problem, config, tv)
            print(f"initial loss on one batch: jax {jl:.6g}, torch {tl:.6g} (rel. diff {abs(jl - tl) / abs(tl):.1e})")
            if abs(jl - tl) > 1e-3 * abs(tl):
                raise SystemExit("the JAX and PyTorch losses disagree: the comparison would not be like for like")
            tv.steps(1)
            variants.append(tv)
        else:
            t0 = time.perf_counter()
            variants.append(JaxVariant(name, problem, config, block=args.steps_per_round))
            print(f"compiled {name} in {time.perf_counter() - t0:.1f} s")
    times = {v.name: [] for v in variants}
    load_before = os.getloadavg()[0]
    for _ in range(args.rounds):
        for v in variants:
            t0 = time.perf_counter()
            v.steps(args.steps_per_round)
            times[v.name].append((time.perf_counter() - t0) / args.steps_per_round)
    # the reference per round: the faster float32 PyTorch configuration (on a loaded machine 1
    # thread can beat 2, whose OpenMP workers then wait for each other); torch-bf16, PyTorch's
    # own mixed precision, gets a column of its own
    def ratios(ref_names, name):
        if not ref_names or name.startswith("torch"):
            return ""
        ref = [min(ts) for ts in zip(*(times[n] for n in ref_names), strict=True)]
        return f"{statistics.median([a / b for a, b in zip(ref, times[name], strict=True)]):.2f}x"

    f32_torch = [n for n in times if n in ("torch", "torch-1t")]
    bf16_torch = [n for n in times if n == "torch-bf16"]
    columns = "| variant | ms / step (median) | steps / s | speed-up vs the faster float32 torch, median over rounds |"
    extra = bool(bf16_torch)
    lines = [columns + (" vs torch-bf16 |" if extra else ""), "|---|---|---|---|" + ("---|" if extra else "")]
    for v in variants:
        ms = statistics.median(times[v.name]) * 1e3
        row = f"| {v.name} | {ms:.1f} | {1e3 / ms:.2f} | {ratios(f32_torch, v.name)} |"
        lines.append(row + (f" {ratios(bf16_torch, v.name)} |" if extra else ""))
    table = "\n".join(lines)
    print(table)
    if args.save:
        head = (f"\n### rocket 6D, {args.depth} x {args.width}, batch {args.batch} "
                f"({platform.processor() or platform.machine()}, {args.threads} threads, jax {jax.__version__}, "
                f"{args.rounds} rounds x {args.steps_per_round} steps, {time.strftime('%Y-%m-%d %H:%M')}, "
                f"1-min load average {load_before:.1f} before / {os.getloadavg()[0]:.1f} after)\n\n")
        with open(args.save, "a") as f:
            f.write(head + table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
