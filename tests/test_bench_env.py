"""The environment benchmark: ours vs the refit-every-step reference (small config)."""

import math

import numpy as np
import pytest

from _helpers import require_module  # tests/ is on sys.path under pytest
require_module("sklearn")

from offripp.bench.env_bench import format_env_bench, run_env_bench  # noqa: E402
from offripp.bench.reference_env import ReferenceGraph, ReferenceLightEnv  # noqa: E402
from offripp.envs.light.env import LightIntensityEnv  # noqa: E402
from offripp.envs.light.graph import PRMGraph  # noqa: E402
from offripp.envs.light.instance import Instance  # noqa: E402

KEYS = {
    "step_speedup", "build_speedup", "max_rel_diff_cov_trace", "ours_steps_per_s",
    "ref_steps_per_s", "ours_ms_per_step", "ref_ms_per_step", "ours_build_s", "ref_build_s",
    "pos_encoding_s", "steps", "episodes", "budget", "num_nodes", "max_rel_diff_shortest",
}


@pytest.fixture(scope="module")
def result():
    return run_env_bench(episodes=1, budget=4, num_nodes=60)


def test_keys_and_config(result):
    assert KEYS <= set(result)
    assert result["episodes"] == 1 and result["budget"] == 4.0 and result["num_nodes"] == 60
    assert result["steps"] > 0


def test_agreement(result):
    assert result["max_rel_diff_cov_trace"] < 1e-6
    assert result["max_rel_diff_shortest"] < 1e-9
    assert result["neighbors_equal"] and result["masks_equal"]
    assert result["max_abs_diff_budget_feature"] < 1e-9


def test_timings_are_positive_finite(result):
    for key in ("step_speedup", "build_speedup", "ours_steps_per_s", "ref_steps_per_s",
                "ours_ms_per_step", "ref_ms_per_step", "ours_build_s", "ref_build_s"):
        value = result[key]
        assert isinstance(value, float) and math.isfinite(value) and value > 0, (key, value)
    assert math.isfinite(result["pos_encoding_s"]) and result["pos_encoding_s"] >= 0


def test_format(result):
    text = format_env_bench(result)
    for word in ("ours", "reference", "step", "graph build", "Tr(P)"):
        assert word in text


def test_reference_graph_matches_prm_graph():
    coords = Instance.sample(7, 40).node_coords
    ours, ref = PRMGraph(coords, 8), ReferenceGraph(coords, 8)
    np.testing.assert_array_equal(ours.neighbors, ref.neighbors)
    np.testing.assert_allclose(ours.shortest, ref.shortest, rtol=1e-12, atol=0)


def test_reference_prior_and_step():
    instance = Instance.sample(101, 30, budget=4.0, start=(0, 0), destination=(1, 1))
    ref = ReferenceLightEnv()
    ref.reset(instance)
    assert ref.cov_trace == pytest.approx(900.0)
    ours = LightIntensityEnv.from_instance(instance, include_pos_encoding=False)
    ours.reset()
    node = int(ours.graph.neighbors[1, np.flatnonzero(ours.action_mask())[-1]])
    reward_ours = ours.move_to(node)
    reward_ref = ref.step_to(node)
    assert reward_ref == pytest.approx(reward_ours, rel=1e-9, abs=1e-12)
    assert ref.cov_trace == pytest.approx(ours.cov_trace, rel=1e-9)
    np.testing.assert_array_equal(ref.action_mask, ours.action_mask())


def test_result_is_json_serialisable(result):
    import json

    assert json.loads(json.dumps(result))["steps"] == result["steps"]
