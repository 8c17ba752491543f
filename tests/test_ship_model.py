"""scripts/ship_model.py's hardware line for a model card: this machine and the priority the
shipping (and so the campaign lane's training before it) ran under."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "ship_model.py"
PROBE = ("import importlib.util; spec = importlib.util.spec_from_file_location('ship_model', {script!r}); "
         "module = importlib.util.module_from_spec(spec); spec.loader.exec_module(module); "
         "print(module.describe_hardware({threads}))")


def _hardware(*prefix: str, threads: int = 1) -> str:
    command = [*prefix, sys.executable, "-c", PROBE.format(script=str(SCRIPT), threads=threads)]
    return subprocess.run(command, capture_output=True, text=True, check=True, timeout=120).stdout.strip()


@pytest.mark.skipif(shutil.which("nice") is None, reason="needs nice")
def test_the_line_names_the_threads_cores_cpu_torch_version_and_nice_value():
    line = _hardware("nice", "-n", "7")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert line.startswith(f"1 torch thread on a {cores}-core ")
    assert f"torch {torch.__version__.split('+')[0]} CPU" in line
    # nice adds to the priority this test already runs at, up to 19
    assert f"nice {min(os.nice(0) + 7, 19)}" in line
    flags = set()
    if Path("/proc/cpuinfo").exists():
        for row in Path("/proc/cpuinfo").read_text().splitlines():
            if row.startswith("flags"):
                flags = set(row.partition(":")[2].split())
                break
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    assert f"({isa})" in line
    assert _hardware(threads=0).startswith("torch's default threads on a ")
    assert _hardware(threads=2).startswith("2 torch threads on a ")


@pytest.mark.skipif(shutil.which("chrt") is None or not hasattr(os, "SCHED_IDLE"), reason="needs Linux's chrt")
def test_idle_priority_is_named():
    assert "at Linux's idle priority (SCHED_IDLE)" in _hardware("chrt", "--idle", "0")
