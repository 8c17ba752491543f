"""offripp bench collect on a tiny graph: figures are consistent (no timing thresholds)."""

import math

from offripp.bench.collect_bench import PAPER_EPISODES, format_collect_bench, run_collect_bench


def test_collect_bench_reports_consistent_figures():
    result = run_collect_bench(episodes=4, num_nodes=30, workers=1, network_episodes=2)
    for key in ("greedy_ours_episodes_per_s", "greedy_loop_episodes_per_s", "network_ours_episodes_per_s",
                "network_loop_episodes_per_s", "load_transitions_per_s", "bytes_per_episode"):
        assert math.isfinite(result[key]) and result[key] > 0
    assert math.isclose(result["paper_dataset_gb"], result["bytes_per_episode"] * PAPER_EPISODES / 1e9)
    assert "ep/s" in format_collect_bench(result)
