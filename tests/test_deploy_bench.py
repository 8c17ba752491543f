"""``offripp bench deploy``: the FLOP count against a hand count, and a small run's report."""

from __future__ import annotations

from pathlib import Path

import pytest

from _helpers import require_module
from offripp.bench.deploy_bench import (_percentile, format_deploy_bench, format_load_test, load_test, network_flops,
                                        run_deploy_bench)
from offripp.deploy.export import example_inputs, load_for_export

require_module("onnxruntime")
require_module("onnx")
EXPERT = Path(__file__).resolve().parents[1] / "models/light/catnipp-expert.pt"


def hand_count(n: int, rows: int | None = None, k: int = 20, d: int = 128, hidden: int = 512) -> int:
    """2 x multiply-adds of one light decision at n nodes; ``rows``: the encoder's queries,
    feed-forward and fusion on that many rows only (as the network runs)."""
    m = n if rows is None else rows
    mac = 4 * d + (n - 1) * 4 * d + n * 32 * d  # destination, node and positional embeddings
    mac += m * d * d + 2 * n * d * d + 2 * m * n * d + m * d * d  # encoder attention: Q, K and V, scores and sum, out
    mac += 2 * m * d * hidden + m * (d + 2) * d  # encoder feed-forward, budget fusion
    mac += 2 * d * 4 * d + 2 * d * d  # LSTM cell, query
    mac += d * d + 2 * k * d * d + 2 * k * d + d * d + 2 * d * hidden  # decoder layer over the k slots
    mac += d * d + k * d * d + k * d + d  # pointer and value heads
    return 2 * mac


@pytest.mark.parametrize("n", [52, 402])
def test_flop_count_matches_a_hand_count(n: int) -> None:
    net, kind, _ = load_for_export(EXPERT)
    inputs = example_inputs(n)
    assert network_flops(net, kind, inputs, rows_needed=False) == hand_count(n)
    assert network_flops(net, kind, inputs, rows_needed=True) == hand_count(n, rows=22)


def test_small_bench_run_reports_every_number() -> None:
    require_module("fastapi")
    require_module("httpx")
    result = run_deploy_bench(str(EXPERT), num_nodes=60, repeats=1, http=True)
    for key in ("belief_ms", "observation_ms", "network_torch_ms", "network_onnx_ms", "network_torch_all_nodes_ms",
                "matmul_gflops", "http_overhead_ms", "http_total_ms"):
        assert result[key] > 0, key
    assert result["decisions"] > 3 and result["nodes"] == 62
    assert result["decision_onnx_ms"] == pytest.approx(result["belief_ms"] + result["observation_ms"]
                                                       + result["network_onnx_ms"])
    assert result["network_gflop"] * 1e9 == pytest.approx(hand_count(62, rows=22))
    assert result["all_nodes_gflop"] * 1e9 == pytest.approx(hand_count(62))
    table = format_deploy_bench(result)
    assert "| network |" in table and "GFLOP/s" in table
    # the shipped waypoint student on the same decisions: every node's score in the export
    assert result["waypoint_torch_ms"] > 0 and result["waypoint_onnx_ms"] > 0
    assert 0 < result["waypoint_candidates"] <= 60
    assert result["waypoint_gflop"] * 1e9 == pytest.approx(waypoint_hand_count(62))
    assert "A waypoint network" in table


def waypoint_hand_count(n: int, k: int = 20, d: int = 128) -> int:
    """2 x multiply-adds of a waypoint decision (WaypointGraph): the decision with every
    node's row, the next-move pointer and value heads replaced by the pointer's query
    (two d x d products) against every node's embedding."""
    return hand_count(n, k=k, d=d) - 2 * (d * d + k * d * d + k * d + d) + 2 * (2 * d * d + n * d)


def test_small_load_test_counts_every_request_and_error() -> None:
    require_module("fastapi")
    require_module("httpx")
    result = load_test("greedy", missions=3, posts=4, pause_s=0.0, num_nodes=40)
    assert result["errors"] == 0, result["error_messages"]
    assert result["posts"] == 12 and result["requests"] == 15  # 4 posts cannot finish a 12 m mission
    assert 0 < result["post_p50_ms"] <= result["post_p95_ms"] <= result["post_max_ms"]
    assert "| 15 | 0 |" in format_load_test(result)


def test_percentile_is_the_nearest_rank() -> None:
    values = [float(v) for v in range(1, 21)]  # 1..20
    assert _percentile(values, 50) == 10.0 and _percentile(values, 95) == 19.0 and _percentile(values, 100) == 20.0
