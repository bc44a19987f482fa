"""What machine a number came from: the CPU's model name and its instruction-set extensions, the
cores, the system. One place for every record that states a machine (training runs, agents'
configs, benchmarks), because timings and float32 rounding differ between CPUs."""

from __future__ import annotations

import os
import platform

__all__ = ["cpu_flags", "cpu_model", "machine_info"]

#: the extensions that change what is fast here (the matrix units, the vector width)
_FLAGS = ("avx2", "avx512f", "amx_bf16", "amx_tile")


def _cpuinfo() -> list[str]:
    try:
        with open("/proc/cpuinfo") as f:
            return f.read().splitlines()
    except OSError:
        return []


def cpu_model() -> str:
    """The CPU's model name where the OS states it (Linux), else the processor or architecture."""
    for line in _cpuinfo():
        if line.lower().startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown"


def cpu_flags() -> tuple[str, ...]:
    """Which of AVX2, AVX-512F and AMX the CPU has (Linux; empty elsewhere)."""
    for line in _cpuinfo():
        if line.startswith("flags"):
            have = set(line.split(":", 1)[1].split())
            return tuple(f for f in _FLAGS if f in have)
    return ()


def machine_info() -> dict:
    return {"cpu": cpu_model(), "cpu_flags": list(cpu_flags()), "cores": os.cpu_count(),
            "system": platform.platform(), "python": platform.python_version()}
