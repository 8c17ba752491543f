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


def best_seconds(fn: Callable[[], object], repeats: int, device: torch.device | str = "cpu") -> float:
    """Shortest wall time of ``repeats`` calls of ``fn``, each bracketed by a synchronisation."""
    best = float("inf")
    for _ in range(max(1, repeats)):
        synchronize(device)
        started = time.perf_counter()
        fn()
        synchronize(device)
        best = min(best, time.perf_counter() - started)
    return best
