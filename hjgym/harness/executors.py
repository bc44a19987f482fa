"""Where sweep chunks run: in this process, in local worker processes, or on a Ray cluster.

An executor maps a top-level function over picklable tasks and yields ``(task_index, result)``
as chunks complete, in any order; the harness puts rows back in sweep order, so results never
depend on the executor. Local processes use the ``spawn`` start method (JAX and ``fork`` do not
mix). Ray is imported only by `RayExecutor`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator, Sequence

__all__ = ["BACKENDS", "Executor", "LocalExecutor", "RayExecutor", "make_executor"]

BACKENDS = ("local", "ray")


class Executor:
    """Abstract: ``run(fn, tasks)`` yields ``(index, fn(tasks[index]))`` as they complete."""

    def run(self, fn: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
        raise NotImplementedError


class LocalExecutor(Executor):
    """``workers == 1``: sequentially in this process; more: a spawn-context process pool."""

    def __init__(self, workers: int = 1):
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer; got {workers}")
        self.workers = int(workers)

    def run(self, fn, tasks):
        if self.workers == 1 or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                yield i, fn(task)
            return
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)), mp_context=ctx)
        try:
            pending = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    i = pending.pop(future)
                    yield i, future.result()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor(Executor):
    """Chunks as Ray tasks (one CPU each). ``address=None`` starts (or joins) a local Ray
    instance; ``"auto"`` or ``"ray://host:port"`` joins a cluster, whose nodes must have hjgym
    (and any user package named by an import path) installed. For a local instance the driver's
    ``sys.path`` and ``HJGYM_CACHE_DIR`` are passed to the workers."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        from hjgym._extras import require

        require("ray", "the ray backend")
        self.address = address
        self.num_cpus = num_cpus

    def _init(self):
        import ray

        if ray.is_initialized():
            return
        import warnings

        with warnings.catch_warnings():  # Ray starts its processes by fork + exec, which JAX warns about
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            self._start(ray)

    def _start(self, ray):
        env_vars = {}
        if os.environ.get("HJGYM_CACHE_DIR"):
            env_vars["HJGYM_CACHE_DIR"] = os.environ["HJGYM_CACHE_DIR"]
        if self.address is None:
            paths = [p for p in sys.path if p and os.path.isdir(p)]
            env_vars["PYTHONPATH"] = os.pathsep.join(paths)
            ray.init(num_cpus=self.num_cpus, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": env_vars}, configure_logging=False)
        else:
            _check_reachable(self.address)
            ray.init(address=self.address, runtime_env={"env_vars": env_vars} if env_vars else None,
                     log_to_driver=False)

    def run(self, fn, tasks):
        import ray

        self._init()
        remote = ray.remote(num_cpus=1, max_retries=1)(fn)
        pending = {remote.remote(task): i for i, task in enumerate(tasks)}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    i = pending.pop(ref)
                    yield i, ray.get(ref)
        finally:
            for ref in pending:
                ray.cancel(ref)


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Fail fast, naming the address, where Ray would wait minutes: ``host:port`` (or
    ``ray://host:port``) must accept a TCP connection within ``timeout_s``. ``"auto"`` (a local
    cluster Ray finds itself) is left to Ray."""
    import socket

    if address == "auto":
        return
    target = address.split("://", 1)[-1]
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"ray address {address!r} is not host:port, ray://host:port or 'auto'")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConnectionError(f"no Ray cluster answers at {address!r} (within {timeout_s:g} s: {exc})") from None


def make_executor(backend: str = "local", *, workers: int = 1, address: str | None = None) -> Executor:
    if backend == "local":
        if address is not None:
            raise ValueError("--address applies to the ray backend only")
        return LocalExecutor(workers)
    if backend == "ray":
        return RayExecutor(address, num_cpus=None if address is not None else max(int(workers), 1))
    raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
