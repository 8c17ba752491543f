"""Page faults and CPU time of OffRIPP policy steps with glibc's default allocator and tuned.

    python benchmarks/malloc_faults.py DATASET_DIR [--episodes 12] [--passes 2] [--modes M ...]

Runs the same OffRIPP policy-phase losses and backward passes (one-episode micro-batches,
as training runs them) on the first ``--episodes`` episodes of the dataset's epoch-0 order,
in one fresh process per allocator mode, one after the other: ``default`` (glibc's own
behaviour, ``OFFRIPP_MALLOC=default``), ``tuned`` (``offripp.parallel.tune_malloc``) and
``threshold-only`` (its thresholds without turning mmap off, as offripp tuned before). Prints minor
page faults, user and system CPU seconds, transitions per CPU-second and peak RSS of each,
and each mode's rate against the first (docs/algorithms.md, "Speed").
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

_CHILD = r"""
import copy, json, resource, sys
import torch
from offripp.parallel import tune_malloc
tuned = tune_malloc()
torch.set_num_threads(1)
from offripp.algos.offripp import OffRIPPConfig, offripp_losses
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import dataset_sequences
from offripp.nets.batch import make_sequence_batch
from offripp.nets.offripp import OffRIPPNet

directory, episodes, passes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
sequences = []
for sequence in dataset_sequences(OfflineDataset(directory), epoch=0, seed=0):
    sequences.append(sequence)
    if len(sequences) == episodes:
        break
batches = [make_sequence_batch([sequence]) for sequence in sequences]
torch.manual_seed(0)
net = OffRIPPNet()
target = copy.deepcopy(net)
config = OffRIPPConfig()
normalizer = float(sum(len(s.actions) for s in sequences))


def one_pass():
    for batch in batches:
        offripp_losses(net, target, config, batch, True, normalizer)["loss"].backward()


one_pass()  # warm-up
before = resource.getrusage(resource.RUSAGE_SELF)
for _ in range(passes):
    one_pass()
after = resource.getrusage(resource.RUSAGE_SELF)
cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
transitions = passes * int(normalizer)
print(json.dumps({"tuned": tuned, "transitions": transitions, "minor_faults": after.ru_minflt - before.ru_minflt,
                  "user_s": after.ru_utime - before.ru_utime, "system_s": after.ru_stime - before.ru_stime,
                  "transitions_per_cpu_s": transitions / cpu, "max_rss_mb": after.ru_maxrss / 1024}))
"""


# Allocator settings by name, as environment variables of the child: glibc's own ("default"),
# offripp's (tune_malloc: no mmap, 1 GB trim threshold), and the thresholds alone (32 MB mmap
# threshold, 1 GB trim threshold: blocks above 32 MB still come from mmap; tune_malloc leaves
# a user's own MALLOC_* settings alone, so these are what the child runs with).
MODES = {"default": {}, "tuned": {},
         "threshold-only": {"MALLOC_MMAP_THRESHOLD_": str(32 * 2**20), "MALLOC_TRIM_THRESHOLD_": str(2**30)}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument("--modes", nargs="+", choices=list(MODES), default=["default", "tuned"])
    args = parser.parse_args()
    base = {name: value for name, value in os.environ.items() if not name.startswith("MALLOC_")}
    results = {}
    for mode in args.modes:
        env = {**base, "OFFRIPP_MALLOC": mode, **MODES[mode]}
        done = subprocess.run([sys.executable, "-c", _CHILD, args.dataset, str(args.episodes), str(args.passes)],
                              env=env, capture_output=True, text=True, check=True)
        results[mode] = json.loads(done.stdout.strip().splitlines()[-1])
        r = results[mode]
        print(f"{mode:>7}: {r['transitions']} transitions, {r['minor_faults']:,} minor faults, user {r['user_s']:.2f} s, "
              f"system {r['system_s']:.2f} s, {r['transitions_per_cpu_s']:.1f} transitions per CPU-second, "
              f"peak RSS {r['max_rss_mb']:.0f} MB")
    first, *others = args.modes
    for mode in others:
        ratio = results[mode]["transitions_per_cpu_s"] / results[first]["transitions_per_cpu_s"]
        print(f"{mode} / {first}: {ratio:.2f}x")


if __name__ == "__main__":
    main()
