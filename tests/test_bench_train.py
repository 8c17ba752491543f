"""`offripp bench train` on a tiny configuration: the figures are consistent with each other."""

import json
import math

import torch

from offripp.bench.timing import matmul_gflops
from offripp.bench.train_bench import STEPS, format_train_bench, run_train_bench, step_flops


def test_train_bench_reports_consistent_figures():
    # batches of two or more episodes: some padding
    result = run_train_bench(num_nodes=30, episodes=3, batch_transitions=30, paper_episodes=100)
    assert result["num_nodes"] == 32 and result["episodes"] == 3 and result["clock"] == "cpu"
    assert result["transitions"] >= 3
    assert math.isclose(result["mean_episode_length"], result["transitions"] / 3)
    assert result["batches"] >= 1
    rates = [result["data_transitions_per_s"]] + [result[f"{name}_transitions_per_s"] for name in STEPS]
    assert all(math.isfinite(rate) and rate > 0 for rate in rates)
    for name in STEPS:
        gflops = result[f"{name}_transitions_per_s"] * result[f"{name}_mflop_per_transition"] / 1e3
        assert math.isclose(result[f"{name}_gflops"], gflops)
        assert math.isclose(result[f"{name}_roofline"], gflops / result["matmul_gflops"])
    # the policy step adds the TD loss and the target forward to the pre-training step's work
    assert result["offripp_policy_mflop_per_transition"] > result["offripp_pretrain_mflop_per_transition"]
    assert result["padding_share"] > 0  # packing skips the padding rows' encoder work
    assert result["bc_whole_batch_mflop_per_transition"] < result["bc_padded_mflop_per_transition"]
    # one-episode micro-batches have no padding at all
    assert result["bc_mflop_per_transition"] <= result["bc_whole_batch_mflop_per_transition"]
    # Data and steps in sequence are slower than either alone.
    assert result["end_to_end_transitions_per_s"] < min(result["data_transitions_per_s"],
                                                        result["offripp_policy_transitions_per_s"])
    assert math.isclose(result["batching_speedup"], result["offripp_policy_transitions_per_s"]
                        / result["offripp_one_episode_batches_transitions_per_s"])
    expected_minutes = 100 * result["mean_episode_length"] / result["end_to_end_transitions_per_s"] / 60
    assert math.isclose(result["paper_epoch_minutes"], expected_minutes)
    json.dumps(result)
    text = format_train_bench(result)
    assert "OffRIPP policy step" in text and "one episode per update" in text and "% of matmul" in text


def test_flop_count_of_a_known_step_and_the_matmul_rate():
    a, b = torch.randn(8, 16), torch.randn(16, 4)
    assert step_flops(lambda batch: a @ b, [None, None]) == 2 * (2 * 8 * 16 * 4)
    # attention through the CPU flash kernel is counted: QK^T and AV, 2 * 2 * L * S * d per head
    q = torch.randn(1, 2, 5, 8)
    assert step_flops(lambda batch: torch.nn.functional.scaled_dot_product_attention(q, q, q), [None]) \
        == 2 * 2 * 2 * 5 * 5 * 8
    assert matmul_gflops(size=64, repeats=2) > 0 and matmul_gflops(size=64, repeats=2, clock="wall") > 0
