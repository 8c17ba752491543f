"""offripp bench policy: runs on a tiny graph and reports consistent figures (no timing thresholds)."""

import math

import torch

from offripp.bench.policy_bench import format_policy_bench, run_policy_bench


def test_policy_bench_reports_consistent_figures():
    threads = torch.get_num_threads()
    try:
        result = run_policy_bench(num_nodes=30, batch=4, decisions=4, ppo_batch=8, ppo_epochs=1, repeats=1, threads=1)
    finally:
        torch.set_num_threads(threads)
    for key in ("batch1_decisions_per_s", "batched_decisions_per_s", "batched_speedup", "ppo_transitions_per_s"):
        assert math.isfinite(result[key]) and result[key] > 0
    # decisions/s and ms figures describe the same measurement
    assert math.isclose(result["batch1_decisions_per_s"], 1e3 / result["batch1_ms_per_decision"])
    assert math.isclose(result["batched_decisions_per_s"], result["batch"] * 1e3 / result["batched_ms_per_forward"])
    assert math.isclose(result["ppo_transitions_per_s"], 8 / result["ppo_update_s"])
    assert "decisions/s" in format_policy_bench(result)


def test_best_seconds_calls_once_per_repeat_and_keeps_the_shortest():
    from offripp.bench import timing

    calls = []
    clock = iter([0.0, 5.0, 10.0, 12.0, 20.0, 23.0])  # three calls lasting 5, 2 and 3 s

    def fake_clock() -> float:
        return next(clock)

    original = timing.time.perf_counter
    timing.time.perf_counter = fake_clock
    try:
        assert timing.best_seconds(lambda: calls.append(1), repeats=3) == 2.0
    finally:
        timing.time.perf_counter = original
    assert len(calls) == 3
