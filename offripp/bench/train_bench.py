"""``offripp bench train``: offline training throughput (transitions per second) and how
close the gradient step comes to the machine's own limit.

Measured in one run, on the same freshly collected episodes (greedy behaviour by default):

* data: rebuilding the episodes' observations from the dataset (GP replay) and assembling
  them into whole-episode batches, as training consumes them;
* gradient steps of BC (NLL), OffRIPP's pre-training phase (NLL) and its policy phase
  (NLL + TD with the target network's extra forward pass), on batches of about
  ``batch_transitions`` decisions of whole episodes (the LSTM runs over each episode), as
  training runs them (gradients accumulated over one-episode micro-batches, see
  ``FitOptions.micro_batch_transitions``) and, side by side, the whole batch at once with
  the encoder packed (only the real observations) and padded (every row of the (episodes x
  longest episode) layout: the earlier loop); and, side by side, as training ran before the
  trunk computed only the node rows a decision reads (``CatnippTrunk.rows_needed`` off:
  the encoder's queries, feed-forward and fusion over all nodes);
* the same OffRIPP policy step fed one episode per batch, the straightforward loop, as the
  baseline of batching;
* the roofline ratio: each step's floating-point operations, counted once with
  ``torch.utils.flop_counter.FlopCounterMode`` (plus the CPU flash-attention kernels, which
  it does not know), times its measured rate, against the GFLOP/s of a dense float32
  square matmul (:func:`matmul_gflops`) measured in the same run with the same threads;
* the projected time of one epoch over a dataset of ``paper_episodes`` episodes of the
  measured mean length, data and OffRIPP policy steps in sequence on one process.
"""

from __future__ import annotations

import copy
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

from offripp.algos.bc import bc_loss
from offripp.algos.offripp import OffRIPPConfig, offripp_losses
from offripp.nets.offripp import OffRIPPNet
from offripp.bench.timing import MATMUL_SIZE, best_seconds, clock_function, cpu_flags, cpu_name, matmul_gflops
from offripp.config import CollectConfig, LightConfig
from offripp.collect import collect
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import dataset_sequences
from offripp.nets.batch import SequenceBatch, episode_groups, make_sequence_batch
from offripp.nets import CatnippNet

PAPER_EPISODES = 18500
STEPS = ("bc", "bc_all_nodes", "bc_whole_batch", "bc_padded", "offripp_pretrain", "offripp_policy",
         "offripp_policy_all_nodes", "offripp_policy_whole_batch", "offripp_policy_padded", "offripp_one_episode_batches")


def _cpu_flash_forward(query, key, value, *args, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


def _cpu_flash_backward(grad_out, query, key, value, *args, **kwargs) -> int:
    return sdpa_backward_flop_count(grad_out, query, key, value)


# The CPU flash-attention kernels (what scaled_dot_product_attention runs on a CPU) are missing
# from torch's FLOP registry; they do the same matmuls as the GPU kernels it knows.
_CPU_ATTENTION_FLOPS = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_flash_forward,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_flash_backward,
}


def step_flops(step: Callable[[SequenceBatch], None], batches: list[SequenceBatch]) -> int:
    """Floating-point operations of one ``step`` over every batch (matmuls and attention:
    what FlopCounterMode counts; elementwise work is not counted)."""
    counter = FlopCounterMode(display=False, custom_mapping=_CPU_ATTENTION_FLOPS)
    with counter:
        for batch in batches:
            step(batch)
    return int(counter.get_total_flops())


def _transitions(batch: SequenceBatch | list[SequenceBatch]) -> int:
    parts = batch if isinstance(batch, list) else [batch]
    return sum(int(part.step_valid.sum()) for part in parts)


def _steps_rate(step: Callable[[Any], None], batches: list[Any], repeats: int, device: str, clock: str) -> float:
    """Transitions per second of ``step`` over ``batches`` (best of ``repeats`` passes); a
    batch is a SequenceBatch or a list of micro-batches that one update accumulates."""
    transitions = sum(_transitions(batch) for batch in batches)
    step(batches[0])  # warm-up

    def one_pass() -> None:
        for batch in batches:
            step(batch)

    return transitions / best_seconds(one_pass, repeats, device, clock)


def run_train_bench(num_nodes: int = 400, episodes: int = 12, batch_transitions: int = 256,
                    behaviour: str = "greedy", threads: int | None = 1, device: str = "cpu", repeats: int = 1,
                    seed: int = 0, paper_episodes: int = PAPER_EPISODES, clock: str | None = None) -> dict[str, Any]:
    """Offline training throughput on ``episodes`` collected episodes; returns a dict.

    ``clock``: "cpu" times the steps and the matmul in CPU seconds of this process, so that
    on a machine shared with other work the rates are those of the core(s) while this
    process ran; "wall" in wall seconds. Default: "cpu" on the CPU with one thread, else
    "wall"."""
    clock = clock or ("cpu" if device == "cpu" and threads == 1 else "wall")
    previous_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    work = Path(tempfile.mkdtemp(prefix="offripp-bench-train-"))
    try:
        collect(CollectConfig(behaviour=behaviour, episodes=episodes, seed=seed, env=LightConfig(num_nodes=num_nodes),
                              episodes_per_shard=episodes, workers=1), work / "data", progress=False)
        dataset = OfflineDataset(work / "data")

        now = clock_function(clock)
        started = now()
        sequences = list(dataset_sequences(dataset, epoch=0, seed=seed))
        groups = list(episode_groups(sequences, batch_transitions))
        batches = [make_sequence_batch(group).to(device) for group in groups]
        data_s = now() - started
        padded = [make_sequence_batch(group, pack=False).to(device) for group in groups]
        transitions = sum(len(sequence.actions) for sequence in sequences)
        rows = sum(len(batch.x.current) for batch in padded)
        observations = sum(len(batch.encoded_rows) for batch in batches)  # real ones: T + 1 per episode
        singles = [make_sequence_batch([sequence]).to(device) for sequence in sequences]

        torch.manual_seed(seed)
        config = OffRIPPConfig(device=device)
        bc_net = CatnippNet().to(device)
        net = OffRIPPNet().to(device)
        target = copy.deepcopy(net)
        bc_opt = torch.optim.Adam(bc_net.parameters(), lr=1e-6)
        opt = torch.optim.Adam(net.parameters(), lr=1e-6)

        # What training runs (FitOptions.micro_batch_transitions = 1): each update accumulates
        # one-episode micro-batches, normalised by the batch's decision count.
        micro = [[make_sequence_batch([episode]).to(device) for episode in group] for group in groups]

        def parts(item: SequenceBatch | list[SequenceBatch]) -> tuple[list[SequenceBatch], float | None]:
            return (item, float(_transitions(item))) if isinstance(item, list) else ([item], None)

        def bc_step(item: SequenceBatch | list[SequenceBatch]) -> None:
            bc_opt.zero_grad()
            micro_batches, normalizer = parts(item)
            for batch in micro_batches:
                bc_loss(bc_net, batch, normalizer).backward()
            bc_opt.step()

        def offripp_step(policy_learning: bool) -> Callable[[SequenceBatch | list[SequenceBatch]], None]:
            def step(item: SequenceBatch | list[SequenceBatch]) -> None:
                opt.zero_grad()
                micro_batches, normalizer = parts(item)
                for batch in micro_batches:
                    offripp_losses(net, target, config, batch, policy_learning, normalizer)["loss"].backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
                opt.step()
            return step

        def on_all_nodes(step: Callable[[SequenceBatch | list[SequenceBatch]], None]
                         ) -> Callable[[SequenceBatch | list[SequenceBatch]], None]:
            def wrapped(item: SequenceBatch | list[SequenceBatch]) -> None:
                for model in (bc_net, net, target):
                    model.trunk.rows_needed = False
                try:
                    step(item)
                finally:
                    for model in (bc_net, net, target):
                        model.trunk.rows_needed = True
            return wrapped

        variants = {"bc": (bc_step, micro), "bc_all_nodes": (on_all_nodes(bc_step), micro),
                    "bc_whole_batch": (bc_step, batches), "bc_padded": (bc_step, padded),
                    "offripp_pretrain": (offripp_step(False), micro),
                    "offripp_policy": (offripp_step(True), micro),
                    "offripp_policy_all_nodes": (on_all_nodes(offripp_step(True)), micro),
                    "offripp_policy_whole_batch": (offripp_step(True), batches),
                    "offripp_policy_padded": (offripp_step(True), padded),
                    "offripp_one_episode_batches": (offripp_step(True), singles)}
        peak = matmul_gflops(device=device, clock=clock)
        measured: dict[str, dict[str, float]] = {}
        for name in STEPS:
            step, inputs = variants[name]
            rate = _steps_rate(step, inputs, repeats, device, clock)
            flops = step_flops(step, inputs) / transitions
            measured[name] = {"transitions_per_s": rate, "mflop_per_transition": flops / 1e6,
                              "gflops": rate * flops / 1e9, "roofline": rate * flops / 1e9 / peak}
        peak = max(peak, matmul_gflops(device=device, clock=clock))  # again after the steps: the best of both
        for values in measured.values():
            values["roofline"] = values["gflops"] / peak
    finally:
        torch.set_num_threads(previous_threads)
        shutil.rmtree(work, ignore_errors=True)
    data_rate = transitions / data_s
    mean_length = transitions / episodes
    policy_rate = measured["offripp_policy"]["transitions_per_s"]
    # Data and gradient steps in sequence on one process (no prefetching worker).
    end_to_end = 1.0 / (1.0 / data_rate + 1.0 / policy_rate)
    result: dict[str, Any] = {
        "device": device, "cpu": cpu_name(), "cpu_flags": cpu_flags(),
        "threads": threads or previous_threads, "clock": clock, "num_nodes": num_nodes + 2,
        "behaviour": behaviour, "episodes": episodes, "transitions": transitions, "mean_episode_length": mean_length,
        "batch_transitions": batch_transitions, "batches": len(batches), "padding_share": 1 - observations / rows,
        "matmul_gflops": peak, "data_transitions_per_s": data_rate,
    }
    for name, values in measured.items():
        result[f"{name}_transitions_per_s"] = values["transitions_per_s"]
        result[f"{name}_mflop_per_transition"] = values["mflop_per_transition"]
        result[f"{name}_gflops"] = values["gflops"]
        result[f"{name}_roofline"] = values["roofline"]
    result.update({
        "batching_speedup": policy_rate / measured["offripp_one_episode_batches"]["transitions_per_s"],
        "packing_speedup": (measured["offripp_policy_whole_batch"]["transitions_per_s"]
                            / measured["offripp_policy_padded"]["transitions_per_s"]),
        "micro_batch_speedup": policy_rate / measured["offripp_policy_whole_batch"]["transitions_per_s"],
        "speedup": policy_rate / measured["offripp_policy_padded"]["transitions_per_s"],
        "rows_needed_speedup": policy_rate / measured["offripp_policy_all_nodes"]["transitions_per_s"],
        "bc_rows_needed_speedup": (measured["bc"]["transitions_per_s"]
                                   / measured["bc_all_nodes"]["transitions_per_s"]),
        "end_to_end_transitions_per_s": end_to_end, "paper_episodes": paper_episodes,
        "paper_epoch_minutes": paper_episodes * mean_length / end_to_end / 60,
    })
    return result


def format_train_bench(result: dict[str, Any]) -> str:
    def line(label: str, name: str, note: str = "") -> str:
        return (f"  {label:<34}: {result[f'{name}_transitions_per_s']:9.1f} transitions/s  "
                f"{result[f'{name}_mflop_per_transition']:6.0f} MFLOP/tr  {result[f'{name}_gflops']:6.1f} GFLOP/s "
                f"= {100 * result[f'{name}_roofline']:4.1f}% of matmul{note}")

    return "\n".join([
        f"train bench: {result['device']} ({result.get('cpu', 'CPU unknown')}, "
        f"{', '.join(result.get('cpu_flags', [])) or 'no AVX flags'}), {result['threads']} torch thread(s), {result['clock']} clock, "
        f"{result['num_nodes']} nodes, "
        f"{result['episodes']} {result['behaviour']} episodes ({result['transitions']} transitions, "
        f"mean length {result['mean_episode_length']:.1f}), batches of ~{result['batch_transitions']} decisions, "
        f"{100 * result['padding_share']:.0f}% of their rows padding",
        f"  dense float32 matmul ({MATMUL_SIZE}^2)     : {result['matmul_gflops']:9.1f} GFLOP/s (the roofline)",
        f"  data (replay + batching)          : {result['data_transitions_per_s']:9.1f} transitions/s",
        line("BC step", "bc"),
        line("BC step, all node rows", "bc_all_nodes", f"   (rows needed {result['bc_rows_needed_speedup']:.2f}x)"),
        line("BC step, whole batch at once", "bc_whole_batch"),
        line("BC step, whole batch, padded", "bc_padded"),
        line("OffRIPP pre-training step", "offripp_pretrain"),
        line("OffRIPP policy step (NLL + TD)", "offripp_policy",
             f"   ({result['speedup']:.2f}x the padded whole batch)"),
        line("OffRIPP policy, all node rows", "offripp_policy_all_nodes",
             f"   (rows needed {result['rows_needed_speedup']:.2f}x)"),
        line("OffRIPP policy, whole batch", "offripp_policy_whole_batch",
             f"   (micro-batches {result['micro_batch_speedup']:.2f}x)"),
        line("OffRIPP policy, whole batch, padded", "offripp_policy_padded",
             f"   (packing {result['packing_speedup']:.2f}x)"),
        line("policy step, one episode per update", "offripp_one_episode_batches",
             f"   (batching {result['batching_speedup']:.1f}x)"),
        f"  one epoch over {result['paper_episodes']} episodes of this length: "
        f"{result['paper_epoch_minutes']:.0f} min (data + policy steps, one process)",
    ])
