"""Timing shared by the benchmarks: clocks that are correct on a GPU as well as on the CPU,
the machine's own compute limit (dense matmul GFLOP/s) and the CPU it was measured on.

CUDA kernels run asynchronously: without a synchronisation the clock stops when the last
kernel is *queued*, not finished, and a GPU benchmark reports a rate it never achieved.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Callable

import torch


def synchronize(device: torch.device | str) -> None:
    """Wait until every kernel queued on ``device`` has finished (no-op on the CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# The clocks by name, as functions of the time module (looked up at each call).
CLOCKS: dict[str, str] = {
    "wall": "perf_counter",
    # CPU seconds of this process (all its threads): on a machine shared with other work the
    # time this process waited for a core is not counted, so a 1-thread rate stays that of
    # the core. Not for GPU work, whose time is spent outside the process.
    "cpu": "process_time",
}


def clock_function(clock: str) -> Callable[[], float]:
    """The clock named ``clock`` ("wall" or "cpu"), read from the time module now."""
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    return getattr(time, CLOCKS[clock])


def best_seconds(fn: Callable[[], object], repeats: int, device: torch.device | str = "cpu",
                 clock: str = "wall") -> float:
    """Shortest time of ``repeats`` calls of ``fn``, each bracketed by a synchronisation, on
    ``clock`` ("wall", or "cpu": see :data:`CLOCKS`)."""
    now = clock_function(clock)
    best = float("inf")
    for _ in range(max(1, repeats)):
        synchronize(device)
        started = now()
        fn()
        synchronize(device)
        best = min(best, now() - started)
    return best


# Side of the square matmul that stands for the machine's limit: large enough to reach the
# BLAS kernel's steady rate, small enough to time in well under a second on one core.
MATMUL_SIZE = 1024


def matmul_gflops(size: int = MATMUL_SIZE, repeats: int = 5, device: str = "cpu", clock: str = "wall",
                  dtype: torch.dtype = torch.float32) -> float:
    """GFLOP/s of a dense ``dtype`` (float32 by default) (size x size) @ (size x size) matmul
    with the current torch threads: the practical compute limit of the core(s) the measured
    work runs on, and the denominator of every roofline ratio the benchmarks report."""
    a = torch.randn(size, size, device=device, dtype=dtype)
    b = torch.randn(size, size, device=device, dtype=dtype)
    a @ b  # warm-up

    def product() -> None:
        for _ in range(4):
            a @ b

    return 4 * 2 * size ** 3 / best_seconds(product, repeats, device, clock) / 1e9


def _cpuinfo_field(name: str) -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(name):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else platform.processor()."""
    return _cpuinfo_field("model name") or platform.processor() or "unknown"


def cpu_flags() -> list[str]:
    """The vector-unit flags that decide which kernels torch runs (avx2, avx512f, fma, neon)."""
    flags = set((_cpuinfo_field("flags") or "").split())
    return [flag for flag in ("avx2", "avx512f", "fma", "neon") if flag in flags]
