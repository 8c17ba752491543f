"""run_tasks: in this process (workers=1) the tasks see one torch thread, as worker processes do;
tune_malloc: freed blocks are reused instead of faulted in again."""

import os
import platform
import resource
import subprocess
import sys

import pytest
import torch

from offripp.parallel import run_tasks, tune_malloc


def _threads(tag: int) -> tuple[int, int]:
    return tag, torch.get_num_threads()


def test_in_process_tasks_run_single_threaded_and_restore_the_setting():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        results = sorted(run_tasks(_threads, [(0,), (1,), (2,)], workers=1))
        assert results == [(0, 1), (1, 1), (2, 1)]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_worker_processes_run_single_threaded():
    results = sorted(run_tasks(_threads, [(0,), (1,)], workers=2))
    assert results == [(0, 1), (1, 1)]


_FAULTS_SCRIPT = """
import resource, sys
import numpy as np
from offripp.parallel import tune_malloc
if sys.argv[1] == "tuned":
    assert tune_malloc()
block = int(sys.argv[2]) * 2**20 // 8  # MB of float64, a training step's activation size
def step():
    blocks = [np.ones(block) for _ in range(4)]  # a step's activations, alive together
    return sum(b.sum() for b in blocks)
step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    step()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"),
                    reason="tune_malloc tunes glibc's malloc")
@pytest.mark.parametrize("megabytes", [8, 48])
def test_tune_malloc_stops_refaulting_freed_blocks(megabytes):
    """20 steps that each hold four blocks and free them: glibc's default trims the freed
    heap top (8 MB blocks) or unmaps the block (48 MB, above any mmap threshold glibc
    accepts) each time, so the next step faults its pages in again; tuned, the freed memory
    is reused without a fault. The environment variables reach the processes started
    afterwards."""
    env = {name: value for name, value in os.environ.items() if not name.startswith("MALLOC_")}
    faults = {}
    for mode in ("default", "tuned"):
        done = subprocess.run([sys.executable, "-c", _FAULTS_SCRIPT, mode, str(megabytes)], env=env,
                              capture_output=True, text=True, check=True)
        faults[mode] = int(done.stdout.split()[-1])
    pages = megabytes * 2**20 // resource.getpagesize()
    # A fresh 48 MB mapping may be backed by transparent huge pages (one fault per 2 MB), so
    # its default count is only bounded by one block's pages over the 20 steps.
    assert faults["default"] > (10 if megabytes < 32 else 1) * pages, faults
    assert faults["tuned"] < pages, faults
    parent = ("import subprocess, sys; from offripp.parallel import tune_malloc; tune_malloc(); "
              "subprocess.run([sys.executable, '-c', 'import os; print(os.environ[\"MALLOC_TRIM_THRESHOLD_\"])'])")
    child = subprocess.run([sys.executable, "-c", parent], env=env, capture_output=True, text=True, check=True)
    assert child.stdout.strip() == str(2**30)


def test_tune_malloc_leaves_a_users_setting_alone(monkeypatch):
    tune_malloc.cache_clear()
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)  # set by an earlier offripp command in this process
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")
    try:
        assert tune_malloc() is False
        assert os.environ["MALLOC_MMAP_THRESHOLD_"] == "65536"
        tune_malloc.cache_clear()
        monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_")
        monkeypatch.setenv("OFFRIPP_MALLOC", "default")
        assert tune_malloc() is False and "MALLOC_MMAP_THRESHOLD_" not in os.environ
    finally:
        tune_malloc.cache_clear()
