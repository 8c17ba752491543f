"""offripp bench collect on a tiny graph: figures are consistent (no timing thresholds)."""

import math

from offripp.bench.collect_bench import PAPER_EPISODES, format_collect_bench, run_collect_bench


def test_collect_bench_reports_consistent_figures():
    result = run_collect_bench(episodes=4, num_nodes=30, workers=1, network_episodes=2)
    for key in ("greedy_ours_episodes_per_s", "greedy_loop_episodes_per_s", "network_ours_episodes_per_s",
                "network_loop_episodes_per_s", "load_transitions_per_s", "load_cached_transitions_per_s",
                "bytes_per_episode", "cache_bytes_per_state", "cache_build_states_per_s"):
        assert math.isfinite(result[key]) and result[key] > 0
    assert math.isclose(result["paper_dataset_gb"], result["bytes_per_episode"] * PAPER_EPISODES / 1e9)
    # The cache holds, per state, GP mean and std and the budget feature (3 float32 per node)
    # plus the slots (int16) and the mask (bool) of the current node's 20 neighbours.
    assert result["cache_bytes_per_state"] >= 32 * 3 * 4 + 20 * 3
    assert "ep/s" in format_collect_bench(result) and "state cache" in format_collect_bench(result)
