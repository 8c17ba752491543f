"""``python tests/_train_child.py MODE offripp-cli-args...``: the ``offripp`` command line, for
tests/test_trainer.py. MODE ``run`` runs it as it is; MODE ``pause`` makes the training stop
for good (waiting to be killed) right after its first mid-epoch checkpoint is written, so that
a test kills it at exactly that point on any machine. Neither changes what is trained."""

import signal
import sys

import offripp.algos.trainer as trainer
from offripp.cli import main

real_save = trainer._save


def save_then_pause(*args, **kwargs):
    path = real_save(*args, **kwargs)
    position = args[4] if len(args) > 4 else kwargs["position"]
    if not kwargs.get("complete", False) and position.episodes_done > 0:
        while True:  # the checkpoint is on disk: wait here for the test's signals
            signal.pause()
    return path


if sys.argv[1] == "pause":
    trainer._save = save_then_pause
elif sys.argv[1] != "run":
    sys.exit(f"MODE must be 'run' or 'pause', got {sys.argv[1]!r}")
sys.exit(main(sys.argv[2:]))
