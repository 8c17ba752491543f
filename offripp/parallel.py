"""Run independent tasks in local worker processes or on a Ray cluster, results as they finish.

Used by evaluation (one task per episode) and collection (one task per shard), and through
:class:`TaskPool` (workers kept alive between rounds) by PPO's rollouts. Workers are
spawned with BLAS/OpenMP pinned to one thread each, and ``workers=1`` runs the tasks in this
process with one thread too: one task per core, no oversubscription, and planning times that
are comparable between methods and worker counts.
"""

from __future__ import annotations

import ctypes
import os
import platform
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from functools import lru_cache
from multiprocessing import get_context
from typing import Any, Callable, Iterator, Sequence

from threadpoolctl import ThreadpoolController

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# glibc malloc tuning (see tune_malloc). mallopt's parameter numbers are glibc's <malloc.h>.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -3, -4
MMAP_THRESHOLD_BYTES = 32 * 2**20  # the largest value glibc accepts on 64-bit systems
TRIM_THRESHOLD_BYTES = 2**30
# No block from mmap at all: blocks above the 32 MB threshold (offline PPO's 1,024-transition
# batches hold 50+ MB activations) would otherwise still be unmapped on free and faulted in
# again at the next step.
MMAP_MAX = 0
_MALLOC_VARIABLES = {"MALLOC_MMAP_THRESHOLD_": MMAP_THRESHOLD_BYTES, "MALLOC_TRIM_THRESHOLD_": TRIM_THRESHOLD_BYTES,
                     "MALLOC_MMAP_MAX_": MMAP_MAX}


@lru_cache(maxsize=1)
def tune_malloc() -> bool:
    """Keep freed memory in the process instead of handing it back to the kernel, in this
    process (``mallopt``) and in every process it starts later (the ``MALLOC_*`` environment
    variables, read by glibc at start-up): every block comes from the heap (no ``mmap``), and
    up to 1 GB of free heap top is kept. Returns whether it did (glibc only; a user's own
    ``MALLOC_MMAP_THRESHOLD_``/``MALLOC_TRIM_THRESHOLD_``/``MALLOC_MMAP_MAX_`` are left alone,
    and ``OFFRIPP_MALLOC=default`` turns the tuning off).

    Why: a training step allocates and frees activation tensors of 1-30 MB. glibc's default
    sends such blocks to ``mmap`` or trims them off the heap top when freed, so the next
    step faults every page in again: on a 400-node OffRIPP step about 400 minor page faults
    per transition, 18% of the process's CPU time in the kernel, 1.3-1.4x slower steps
    (docs/algorithms.md, "Speed"); offline PPO's larger blocks spent 25% of its CPU time in
    the kernel. The cost is memory the process keeps: the high-water mark it reached anyway,
    plus the heap's fragmentation (peak RSS +6% on an OffRIPP step, +35% on offline PPO).
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    if os.environ.get("OFFRIPP_MALLOC") == "default" or any(name in os.environ for name in _MALLOC_VARIABLES):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    if not (libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) and libc.mallopt(_M_TRIM_THRESHOLD,
                                                                                  TRIM_THRESHOLD_BYTES)
            and libc.mallopt(_M_MMAP_MAX, MMAP_MAX)):
        return False
    os.environ.update({name: str(value) for name, value in _MALLOC_VARIABLES.items()})
    return True


@lru_cache(maxsize=1)
def blas_controller() -> ThreadpoolController:
    """The process-wide threadpoolctl controller (inspecting the libraries costs ~2 ms, once).
    Use ``with blas_controller().limit(limits=1, user_api="blas"):`` around small dense
    linear algebra, where extra BLAS threads only contend."""
    return ThreadpoolController()


@contextmanager
def single_threaded_children() -> Iterator[None]:
    """Processes started inside the block inherit one-thread BLAS/OpenMP settings."""
    saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    os.environ.update({name: "1" for name in _THREAD_VARIABLES})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def connect_ray(ray_address: str) -> Any:
    """The ``ray`` module, connected to ``ray_address`` ('auto', an address, or 'local' for a
    local cluster) unless already connected; its workers get one BLAS/OpenMP thread each."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs the optional extra: pip install 'offripp[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True,
                 runtime_env={"env_vars": {name: "1" for name in _THREAD_VARIABLES}})
    return ray


def run_tasks(fn: Callable[..., Any], tasks: Sequence[tuple], workers: int = 0,
              ray_address: str | None = None) -> Iterator[Any]:
    """Yield ``fn(*task)`` for every task, in completion order.

    ``workers``: local processes (0 = one per core, 1 = in this process). ``ray_address``:
    'auto', a cluster address or 'local' to run on Ray instead (optional extra).
    """
    if not tasks:
        return
    if ray_address:
        ray = connect_ray(ray_address)
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(*task) for task in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
        return
    count = min(workers or os.cpu_count() or 1, len(tasks))
    if count == 1:
        yield from _in_this_process(fn, tasks)
        return
    with single_threaded_children():
        with ProcessPoolExecutor(max_workers=count, mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(fn, *task) for task in tasks]
            try:
                for future in as_completed(futures):
                    yield future.result()
            except BaseException:
                for future in futures:
                    future.cancel()
                raise


def _in_this_process(fn: Callable[..., Any], tasks: Sequence[tuple]) -> Iterator[Any]:
    """The tasks in this process, one torch and BLAS thread as in the workers: planning times
    do not depend on the worker count, and a busy machine is not oversubscribed (default
    threading measured 10x slower per decision here). The caller's settings come back after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with blas_controller().limit(limits=1):
            for task in tasks:
                yield fn(*task)
    finally:
        torch.set_num_threads(threads)


class TaskPool:
    """Workers kept alive across calls of :meth:`map`, for work that comes in rounds (PPO
    rollouts): ``workers`` local processes (0 = one per core), spawned with one BLAS/OpenMP
    thread each, or tasks on Ray (``ray_address``: 'auto', an address or 'local'). Use as a
    context manager, or call :meth:`close`.
    """

    def __init__(self, workers: int = 0, ray_address: str | None = None) -> None:
        if workers < 0:
            raise ValueError("workers must be >= 0 (0 = one per core)")
        self.ray_address = ray_address
        self._pool: ProcessPoolExecutor | None = None
        if ray_address:
            ray = connect_ray(ray_address)
            self.size = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        else:
            self.size = workers or os.cpu_count() or 1
            if self.size > 1:
                self._pool = ProcessPoolExecutor(max_workers=self.size, mp_context=get_context("spawn"))

    def map(self, fn: Callable[..., Any], tasks: Sequence[tuple]) -> list[Any]:
        """``[fn(*task) for task in tasks]``, run by the workers; results in task order."""
        if self.ray_address:
            import ray

            remote = ray.remote(num_cpus=1)(fn)
            return ray.get([remote.remote(*task) for task in tasks])
        if self._pool is None:
            return [fn(*task) for task in tasks]
        with single_threaded_children():  # processes spawned by these submits get one thread
            futures = [self._pool.submit(fn, *task) for task in tasks]
        try:
            return [future.result() for future in futures]
        except BaseException:
            for future in futures:
                future.cancel()
            raise

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "TaskPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
