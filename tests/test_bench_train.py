"""`offripp bench train` on a tiny configuration: the figures are consistent with each other."""

import json
import math

from offripp.bench.train_bench import format_train_bench, run_train_bench


def test_train_bench_reports_consistent_figures():
    result = run_train_bench(num_nodes=30, episodes=3, batch_transitions=16, paper_episodes=100)
    assert result["num_nodes"] == 32 and result["episodes"] == 3
    assert result["transitions"] >= 3
    assert math.isclose(result["mean_episode_length"], result["transitions"] / 3)
    assert result["batches"] >= 1
    rates = [result[key] for key in ("data_transitions_per_s", "bc_transitions_per_s",
                                     "offripp_pretrain_transitions_per_s", "offripp_policy_transitions_per_s",
                                     "offripp_one_episode_batches_transitions_per_s")]
    assert all(math.isfinite(rate) and rate > 0 for rate in rates)
    # Data and steps in sequence are slower than either alone.
    assert result["end_to_end_transitions_per_s"] < min(result["data_transitions_per_s"],
                                                        result["offripp_policy_transitions_per_s"])
    assert math.isclose(result["batching_speedup"], result["offripp_policy_transitions_per_s"]
                        / result["offripp_one_episode_batches_transitions_per_s"])
    expected_minutes = 100 * result["mean_episode_length"] / result["end_to_end_transitions_per_s"] / 60
    assert math.isclose(result["paper_epoch_minutes"], expected_minutes)
    json.dumps(result)
    text = format_train_bench(result)
    assert "OffRIPP policy step" in text and "one episode per batch" in text
