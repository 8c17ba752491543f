"""``python tests/_train_child.py DELAY_S offripp-cli-args...``: the ``offripp`` command line,
with every training episode delayed by DELAY_S seconds (the episodes and the result are
unchanged), so that a test can kill the training mid-epoch (tests/test_trainer.py)."""

import sys
import time

import offripp.data.sequences as sequences
from offripp.cli import main

real_sequences = sequences.dataset_sequences
delay = float(sys.argv[1])


def slow_sequences(*args, **kwargs):
    for episode in real_sequences(*args, **kwargs):
        time.sleep(delay)
        yield episode


sequences.dataset_sequences = slow_sequences
sys.exit(main(sys.argv[2:]))
