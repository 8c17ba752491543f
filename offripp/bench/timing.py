"""Wall-clock timing of torch work that is correct on a GPU as well as on the CPU.

CUDA kernels run asynchronously: without a synchronisation the clock stops when the last
kernel is *queued*, not finished, and a GPU benchmark reports a rate it never achieved.
"""

from __future__ import annotations

import time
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
