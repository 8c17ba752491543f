"""The RAOr benchmark: every engine plans the same routes; the counted scoring FLOPs."""

from __future__ import annotations

import pytest

from offripp.bench.raor_bench import _scoring_flops, format_raor_bench, run_raor_bench
from offripp.planners import raor_fill


@pytest.fixture(scope="module")
def result():
    return run_raor_bench(episodes=1, budget=3.0, num_nodes=60, iterations=2, repeats=1)


def test_engines_agree_and_rates_are_positive(result):
    expected = {"reference", "numpy"} | ({"compiled"} if raor_fill.COMPILED else set())
    assert set(result["engines"]) == expected
    assert result["same_routes"] is True
    assert result["decisions"] > 0
    for row in result["engines"].values():
        assert row["decisions_per_s"] > 0 and row["routes_per_s"] > 0
    assert result["scoring_gflops"] > 0 and 0 < result["scoring_fraction_of_matmul"]
    text = format_raor_bench(result)
    assert "same routes: yes" in text and "float64 matmul" in text


def test_scoring_flops_by_hand():
    # p = 2 points, m = 3 readings, T = 5 targets:
    # 9*2 + 2*4*3 + 2*2*3*5 + 8/3 + 2*4*5 + 2*2*5 = 18 + 24 + 60 + 8/3 + 40 + 20
    assert _scoring_flops(2, 3, 5) == pytest.approx(162 + 8 / 3)
