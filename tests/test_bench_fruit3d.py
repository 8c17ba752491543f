"""The fruit3d benchmark: the env against its first implementation, the belief against a
scikit-learn refit (tiny lattice)."""

import json
import subprocess
import sys

import pytest

from _helpers import require_module  # tests/ is on sys.path under pytest
require_module("sklearn")

from offripp.bench.fruit3d_bench import format_fruit3d_bench, run_fruit3d_bench  # noqa: E402


def test_bench_agrees_with_the_sklearn_refit():
    result = run_fruit3d_bench(lattice_size=6, budget=3.0, seed=5, steps=5, repeats=1)
    assert result["steps"] == 5 and result["lattice_points"] == 6 ** 3 * 4
    assert result["measurements"] >= 1
    # Both beliefs are the same posterior: T agrees after every step (float32 lattice arrays).
    assert result["max_rel_diff_trace"] < 1e-5
    assert result["ours_ms_per_step"] > 0 and result["ref_ms_per_step"] > 0
    # The env against its first implementation: the same outputs byte for byte, both timed.
    assert result["env_bit_identical"] is True
    assert result["env_step_ms"] > 0 and result["env_step_ms_reference"] > 0 and result["env_speedup"] > 0
    text = format_fruit3d_bench(result)
    assert "speedup" in text and "6^3 x 4" in text and "bit-identical" in text


def test_whole_episode_and_bad_arguments():
    result = run_fruit3d_bench(lattice_size=4, budget=1.0, seed=1, steps=None, repeats=1)
    assert result["steps"] >= 1
    with pytest.raises(ValueError):
        run_fruit3d_bench(lattice_size=1)
    with pytest.raises(ValueError):
        run_fruit3d_bench(lattice_size=4, steps=0)


def test_cli_json():
    out = subprocess.run([sys.executable, "-m", "offripp.cli", "bench", "fruit3d", "--lattice-size", "4",
                          "--budget", "2", "--steps", "3", "--repeats", "1", "--json"],
                         capture_output=True, text=True, check=True)
    assert json.loads(out.stdout)["steps"] == 3


def test_profile_splits_env_step_into_its_parts():
    result = run_fruit3d_bench(lattice_size=5, budget=2.0, seed=3, steps=4, repeats=1, profile=True)
    parts = result["env_profile_ms_per_step"]
    for env in ("reference", "ours"):
        # Every part is inside env.step: each is timed and together they do not exceed it.
        assert all(parts[env][label] > 0 for label in parts[env] if not label.startswith("graph")), parts[env]
        assert sum(v for k, v in parts[env].items() if k != "env.step") <= parts[env]["env.step"] * 1.01
    assert "profile of env.step" in format_fruit3d_bench(result)
    assert run_fruit3d_bench(lattice_size=4, budget=1.0, seed=1, steps=2, repeats=1)["env_profile_ms_per_step"] is None
