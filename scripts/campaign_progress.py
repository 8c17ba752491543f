"""How far a campaign's collection or training has got, and how long it will take at its
recent pace: one line for `bash scripts/table1_campaign.sh status` (and table2's).

    python scripts/campaign_progress.py data DATASET_DIR
    python scripts/campaign_progress.py training RUN_DIR DATASET_DIR

``data``: "134 of 185 shards (72%)", and while shards keep arriving (the newest is under
``--recent-min`` minutes old) the pace of the last ``--window`` shards (a gap of over 4x
their median between two of them, a stop, left out) and the time left at it.

``training``: "432,823 of 582,521 transitions (74%)" (the run's ``config.json`` gives its
passes, the dataset's manifest its transitions), the pace of the last ``--window`` logged
updates (``log.csv``'s ``wall_s``: the training's own clock, which stands still while it is
stopped) and the time left at it.

The time left is the recent pace carried forward: a lane that gains or loses a neighbour on
the cores changes it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path


def _duration(seconds: float) -> str:
    minutes = seconds / 60.0
    return f"{minutes:.0f} min" if minutes < 90 else f"{minutes / 60.0:.1f} h"


def data_progress(directory: Path, window: int = 10, recent_min: float = 30.0, now: float | None = None) -> str:
    """The line for a dataset being collected (its manifest lists the shards written)."""
    manifest = json.loads((directory / "manifest.json").read_text())
    done, total = len(manifest["shards"]), int(manifest["num_shards"])
    line = f"{done} of {total} shards ({100.0 * done / total:.0f}%)"
    times = sorted((directory / entry["file"]).stat().st_mtime for entry in manifest["shards"].values()
                   if (directory / entry["file"]).is_file())
    now = time.time() if now is None else now
    if done < total and len(times) > window and now - times[-1] < 60.0 * recent_min:
        # the gaps between the last shards, less any stop of the collection: a gap over 4x the
        # median positive gap (workers finish shards in bunches, so many gaps are ~0)
        gaps = [later - earlier for earlier, later in zip(times[-1 - window:-1], times[-window:])]
        positive = sorted(gap for gap in gaps if gap > 0)
        gaps = [gap for gap in gaps if positive and gap <= 4.0 * positive[len(positive) // 2]]
        if sum(gaps) > 0:
            per_shard = sum(gaps) / len(gaps)
            line += (f"; {60.0 / per_shard * 60.0:.0f} shards an hour of late, "
                     f"about {_duration(per_shard * (total - done))} more at that pace")
    return line


def dataset_transitions(directory: Path) -> int:
    """Transitions in a complete dataset, from its manifest."""
    manifest = json.loads((directory / "manifest.json").read_text())
    return sum(int(entry["transitions"]) for entry in manifest["shards"].values())


def training_progress(run: Path, dataset: Path, log: Path | None = None, window: int = 100) -> str:
    """The line for an unfinished training: its last logged update against its budget of
    transitions (passes x the dataset's transitions, as the fit loop counts them)."""
    log = log or run / "log.csv"
    with log.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        return "no update logged yet"
    seen = int(rows[-1]["transitions"])
    config = run / "config.json" if (run / "config.json").is_file() else log.parent / "config.json"
    passes = float(json.loads(config.read_text()).get("epochs", 1.0))
    try:
        budget = int(math.ceil(passes * dataset_transitions(dataset)))  # as the fit loop counts it
    except OSError:  # a fresh machine before its data are rebuilt
        return f"{seen:,} transitions (no dataset at {dataset} to give the total)"
    line = f"{seen:,} of {budget:,} transitions ({100.0 * seen / budget:.0f}%)"
    if len(rows) > window:
        first, last = rows[-1 - window], rows[-1]
        seconds = float(last["wall_s"]) - float(first["wall_s"])
        transitions = int(last["transitions"]) - int(first["transitions"])
        if seconds > 0 and transitions > 0:
            line += (f"; the last {window} updates took {seconds / window:.1f} s each, "
                     f"about {_duration(seconds / transitions * max(budget - seen, 0))} more at that pace")
    return line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    data = commands.add_parser("data", help="a dataset being collected")
    data.add_argument("dataset", type=Path)
    data.add_argument("--window", type=int, default=10, help="shards the pace is taken over (default 10)")
    data.add_argument("--recent-min", type=float, default=30.0,
                      help="no pace unless the newest shard is younger than this (default 30 min)")
    training = commands.add_parser("training", help="an unfinished training")
    training.add_argument("run", type=Path, help="its run folder (runs/ALGO/NAME)")
    training.add_argument("dataset", type=Path, help="the dataset it trains on")
    training.add_argument("--log", type=Path, help="its log.csv, if not in the run folder (a committed copy)")
    training.add_argument("--window", type=int, default=100, help="updates the pace is taken over (default 100)")
    args = parser.parse_args(argv)
    try:
        if args.command == "data":
            print(data_progress(args.dataset, args.window, args.recent_min))
        else:
            print(training_progress(args.run, args.dataset, args.log, args.window))
    except (OSError, ValueError, KeyError) as err:  # a half-written or missing file: say so, no traceback
        print(f"progress unknown ({err})")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
