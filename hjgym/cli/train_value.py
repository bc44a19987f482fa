"""``hjgym train-value NAME``: train (or resume) a named neural value function, save it, and
optionally verify it (JAX loads when the command runs, not for --help)."""

from __future__ import annotations

import json
import time
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    """``hjgym train-value NAME``: DeepReach training, resumable (hjgym.cli.train_value)."""
    p = sub.add_parser("train-value", help="train a neural (DeepReach) value function; run again to resume")
    from hjgym.problems import problem_names

    p.add_argument("problem", choices=problem_names("neural"), help="a neural problem of hjgym.problems")
    for flag, kind, text in [("--width", int, "units per sine layer"), ("--depth", int, "sine layers"),
                             ("--batch", int, "states per step"), ("--steps", int, "total steps"),
                             ("--pretrain-steps", int, "steps on the boundary condition alone, first"),
                             ("--curriculum-steps", int, "steps over which the time horizon grows"),
                             ("--lr", float, "Adam learning rate"),
                             ("--lr-half-life", int, "halve the learning rate every this many steps"),
                             ("--seed", int, "the run's random seed"),
                             ("--chunk", int, "batch chunk (speed only)"),
                             ("--streams", int, "chunks computed side by side per device (speed only)"),
                             ("--devices", int, "local devices each batch is split across (speed only; "
                                                "default all, on a CPU at most one per 2048 states)"),
                             ("--cpu-devices", int, "CPU devices to create (default: one per core)"),
                             ("--time-limit", float, "stop after this many seconds with a checkpoint"),
                             ("--verify", int, "then verify with this many scenario samples")]:
        p.add_argument(flag, type=kind, default=None, help=text)
    p.add_argument("--backward-precision", choices=["float32", "bfloat16", "auto"], default=None,
                   help="operands of the backward pass's width x width matmuls (bfloat16: faster on AMX CPUs "
                        "and tensor-core GPUs; auto: bfloat16 there, else float32; part of the run's "
                        "fingerprint). Default: the rocket preset's (bfloat16, the shipped run), auto otherwise")
    p.add_argument("--epsilon", type=float, default=1e-3, help="verification violation rate")
    p.add_argument("--beta", type=float, default=1e-10, help="verification confidence 1 - beta")
    p.add_argument("--checkpoint-dir", default=None, help="default: <cache>/neural")
    p.add_argument("--no-resume", action="store_true", help="start over even if a checkpoint exists")
    p.add_argument("--out", default=None, help="where to save the trained value function (.npz)")
    p.add_argument("--report", default=None, help="write the run's record (JSON) here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _config(args):
    from hjgym.problems.neural import TRAIN_CONFIGS

    changes = {k: v for k, v in {"width": args.width, "depth": args.depth, "batch_size": args.batch,
                                 "steps": args.steps, "pretrain_steps": args.pretrain_steps,
                                 "curriculum_steps": args.curriculum_steps, "learning_rate": args.lr,
                                 "lr_half_life": args.lr_half_life,
                                 "seed": args.seed, "chunk_size": args.chunk, "streams": args.streams,
                                 "devices": args.devices,
                                 "backward_precision": args.backward_precision}.items() if v is not None}
    return TRAIN_CONFIGS[args.problem].replace(**changes)


def _ask_for_cpu_devices(args) -> None:
    """One CPU device per core (or ``--cpu-devices``), set before anything runs JAX: each batch
    is then split across them (`TrainConfig.devices`). A process that already ran JAX (a caller
    in Python) keeps the devices it has; asking for another number there is an error."""
    import jax

    from hjgym.reach.neural.training import _cpu_count

    want = _cpu_count() if args.cpu_devices is None else args.cpu_devices
    if want < 1:
        raise SystemExit(f"--cpu-devices must be >= 1; got {want}")
    try:
        jax.config.update("jax_num_cpu_devices", want)
    except RuntimeError:
        have = jax.local_device_count("cpu")
        if args.cpu_devices is not None and have != want:
            raise SystemExit(f"--cpu-devices {want}: JAX already runs in this process with {have} CPU "
                             "device(s), and their number can only be set before it starts") from None


def run(args) -> int:
    _ask_for_cpu_devices(args)  # first: before anything runs JAX (importing hjgym does not)
    import jax

    from hjgym.problems import cache_dir, get_problem
    from hjgym.reach.neural import io as nio
    from hjgym.reach.neural.training import fingerprint, resolve_config, train
    from hjgym.reach.neural.verification import verify

    problem = get_problem(args.problem, "neural")
    config = resolve_config(problem, _config(args))
    fp = fingerprint(problem, config)
    ckpt_dir = Path(args.checkpoint_dir) if args.checkpoint_dir else cache_dir() / "neural"
    print(f"{problem.name}: {type(problem.dynamics).__name__}, {problem.mode}, T = {problem.horizon} s; "
          f"{config.depth} x {config.width} sine network, batch {config.batch_size}, {config.steps} steps "
          f"(pretrain {config.pretrain_steps}, curriculum {config.curriculum_steps}), lr {config.learning_rate}, "
          f"value scale {config.value_scale:.4g}; jax {jax.__version__} on {jax.devices()[0]}, the batch split "
          f"across {config.resolved_devices()} device(s), chunks of {config.resolved_chunk()}, "
          f"{config.resolved_streams()} at a time")
    print(f"fingerprint {fp[:16]}; checkpoints in {ckpt_dir}")
    from hjgym.reach.neural.config import preferred_backward_precision

    preferred = preferred_backward_precision()
    if config.backward_precision != preferred:
        print(f"note: the backward pass runs in {config.backward_precision}, but this machine is faster in "
              f"{preferred} (bfloat16 needs AMX or a GPU); --backward-precision auto chooses it (a run of its own "
              "fingerprint)")
    started = time.perf_counter()
    result = train(problem, config, checkpoint_dir=ckpt_dir, resume=not args.no_resume, progress=not args.quiet,
                   time_limit=args.time_limit)
    session = time.perf_counter() - started
    last = result.history[-1] if len(result.history) else None
    print(f"step {result.step}/{config.steps} ({'finished' if result.finished else 'not finished: run again'}); "
          f"this session {session:.0f} s with compilation; training time over all sessions {result.wall_time_s:.0f} s"
          + (f"; loss {last[1]:.4g}" if last is not None else ""))
    if len(result.checks):
        print(f"impossible values at t = 0: V < min l on {100 * result.checks[-1, 1]:.1f}% of the training box, "
              f"V > l on {100 * result.checks[-1, 2]:.1f}% (no value function of l has either)")
    record = {"problem": problem.name, "fingerprint": fp, "config": config.describe(), "step": result.step,
              "finished": result.finished, "wall_time_s": result.wall_time_s,
              "training": result.value_function.metadata.get("training")}
    vf = result.value_function
    if result.finished or args.out:
        out = Path(args.out) if args.out else cache_dir() / "neural" / f"{problem.name}-{fp[:16]}.npz"
        nio.save(vf, out, fp)
        print(f"saved {out}")
        record["saved"] = str(out)
    if args.verify:
        report = verify(vf, problem.dynamics, args.verify, beta=args.beta, epsilon=args.epsilon,
                        box=problem.verification_box)
        print(report.summary())
        record["verification"] = report.to_dict()
    if args.report:
        Path(args.report).write_text(json.dumps(record, indent=2, sort_keys=True))
        print(f"wrote {args.report}")
    return 0
