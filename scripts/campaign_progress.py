"""How far a campaign's collection or training has got, and how long it will take at its
recent pace: one line for `bash scripts/table1_campaign.sh status` (and table2's).

    python scripts/campaign_progress.py data DATASET_DIR
    python scripts/campaign_progress.py cache DATASET_DIR
    python scripts/campaign_progress.py training RUN_DIR DATASET_DIR [--passes 0.1] [--log LOG]

``data``: "134 of 185 shards (72%)", and while shards keep arriving (the newest is under
``--recent-min`` minutes old) the pace of the last ``--window`` shards and the time left at
it. ``cache``: the same for a complete dataset's state cache (``offripp dataset cache``).

``training``: "432,823 of 582,521 transitions (74%)" (``--passes``, the step's ``--epochs``,
times the transitions of the complete dataset: the budget the fit loop counts to) and, while
its log is being written (its newest row under ``--recent-min`` minutes old), the pace of the
last ``--window`` logged updates (``log.csv``'s ``wall_s``) and the time left at it.

A pace leaves out the stops in its window (a paused or restarted lane; ``wall_s`` also runs on
while a process is stopped with SIGSTOP): a gap between two shards longer than 1.5x the
window's longest shard (each shard's ``seconds`` in the manifest), a gap between two updates
or two cache shards of over 4x the window's mean gap. The time left is the recent pace carried forward: a lane that gains or
loses a neighbour on the cores changes it.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

from offripp.data.cache import cache_path
from offripp.data.format import read_manifest


def _duration(seconds: float) -> str:
    minutes = round(seconds / 60.0)
    return f"{minutes} min" if minutes < 90 else f"{seconds / 3600.0:.1f} h"


def seconds_per_step(times: list[float], longest_step: float | None = None) -> float | None:
    """Mean seconds between consecutive ``times`` (ascending), less the stops. A stop is a gap
    longer than 1.5x ``longest_step`` where that is known (a collection worker's longest shard
    in the window: with the workers busy, no two shards finish further apart), else a gap of
    over 4x the mean gap (a training's updates, one at a time). None without a positive gap."""
    gaps = [later - earlier for earlier, later in zip(times, times[1:])]
    if not gaps or sum(gaps) <= 0:
        return None
    limit = 1.5 * longest_step if longest_step else 4.0 * sum(gaps) / len(gaps)
    kept = [gap for gap in gaps if gap <= limit]
    return sum(kept) / len(kept) if kept and sum(kept) > 0 else None


def _mtime(path: Path) -> float | None:
    try:
        return path.stat().st_mtime
    except OSError:  # removed meanwhile (a damaged shard dropped, a cache rebuilt)
        return None


def data_progress(directory: Path, window: int = 10, recent_min: float = 30.0, now: float | None = None) -> str:
    """The line for a dataset being collected (its manifest lists the shards written)."""
    manifest = read_manifest(directory)
    written = sorted(((mtime, entry) for entry in manifest["shards"].values()
                      if (mtime := _mtime(directory / entry["file"])) is not None), key=lambda pair: pair[0])
    # each shard's own collection time (seconds): the longest of the window bounds a gap without a stop
    longest = max((float(entry.get("seconds", 0.0)) for _, entry in written[-1 - window:]), default=0.0)
    return _shards_line(len(manifest["shards"]), [mtime for mtime, _ in written], int(manifest["num_shards"]),
                        window, recent_min, now, longest or None)


def cache_progress(directory: Path, window: int = 10, recent_min: float = 30.0, now: float | None = None) -> str:
    """The line for the state cache of a complete dataset being built (a file per shard)."""
    manifest = read_manifest(directory)
    files = [cache_path(directory, entry) for entry in manifest["shards"].values()]
    times = sorted(mtime for file in files if (mtime := _mtime(file)) is not None)
    return _shards_line(len(times), times, len(files), window, recent_min, now)


def _shards_line(done: int, times: list[float], total: int, window: int, recent_min: float, now: float | None,
                 longest_step: float | None = None) -> str:
    """``done`` of ``total`` shards, and the pace of the last ``window`` ones from their
    sorted modification ``times``."""
    line = f"{done} of {total} shards ({100.0 * done / max(total, 1):.0f}%)"
    now = time.time() if now is None else now
    if done < total and len(times) > window and now - times[-1] < 60.0 * recent_min:
        per_shard = seconds_per_step(times[-1 - window:], longest_step)
        if per_shard:
            line += (f"; {3600.0 / per_shard:.0f} shards an hour recently, "
                     f"about {_duration(per_shard * (total - done))} more at that pace")
    return line


def dataset_transitions(directory: Path) -> int | None:
    """Transitions in a complete dataset (its manifest), None while it is incomplete."""
    manifest = read_manifest(directory)
    if not manifest.get("complete"):
        return None
    return sum(int(entry["transitions"]) for entry in manifest["shards"].values())


def _logged_updates(log: Path) -> list[dict[str, str]]:
    """The log's rows with a transition count and a time (a row being written has neither)."""
    with log.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    return [row for row in rows if (row.get("transitions") or "").isdigit() and row.get("wall_s")]


def training_progress(run: Path, dataset: Path, passes: float = 1.0, log: Path | None = None, window: int = 100,
                      recent_min: float = 30.0, now: float | None = None) -> str:
    """The line for an unfinished training: its last logged update against its budget of
    transitions (``passes`` x the dataset's transitions, as the fit loop counts them)."""
    log = log or run / "log.csv"
    rows = _logged_updates(log)
    if not rows:
        return "no update logged yet"
    seen = int(rows[-1]["transitions"])
    try:
        transitions = dataset_transitions(dataset)
    except ValueError:  # a fresh machine before its data are rebuilt (no manifest)
        transitions = None
    if not transitions:
        return f"{seen:,} transitions (no complete dataset at {dataset} to give the total)"
    budget = int(math.ceil(passes * transitions))
    line = f"{seen:,} of {budget:,} transitions ({100.0 * seen / budget:.0f}%)"
    now = time.time() if now is None else now
    if len(rows) > window and now - log.stat().st_mtime < 60.0 * recent_min and seen < budget:
        recent = rows[-1 - window:]
        per_update = seconds_per_step([float(row["wall_s"]) for row in recent])
        per_transition = (int(recent[-1]["transitions"]) - int(recent[0]["transitions"])) / window
        if per_update and per_transition > 0:
            line += (f"; the last {window} updates took {per_update:.1f} s each, "
                     f"about {_duration(per_update / per_transition * (budget - seen))} more at that pace")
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
    cache = commands.add_parser("cache", help="a complete dataset's state cache being built")
    cache.add_argument("dataset", type=Path)
    cache.add_argument("--window", type=int, default=10, help="shards the pace is taken over (default 10)")
    cache.add_argument("--recent-min", type=float, default=30.0,
                       help="no pace unless the newest cache shard is younger than this (default 30 min)")
    training = commands.add_parser("training", help="an unfinished training")
    training.add_argument("run", type=Path, help="its run folder (runs/ALGO/NAME)")
    training.add_argument("dataset", type=Path, help="the dataset it trains on")
    training.add_argument("--passes", type=float, default=1.0,
                          help="passes over the data, the training's --epochs (default 1; offline PPO's 0.1)")
    training.add_argument("--log", type=Path, help="its log.csv, if not in the run folder (a committed copy)")
    training.add_argument("--window", type=int, default=100, help="updates the pace is taken over (default 100)")
    training.add_argument("--recent-min", type=float, default=30.0,
                          help="no pace unless the log was written within this (default 30 min)")
    args = parser.parse_args(argv)
    try:
        if args.command in ("data", "cache"):
            progress = data_progress if args.command == "data" else cache_progress
            print(progress(args.dataset, args.window, args.recent_min))
        else:
            print(training_progress(args.run, args.dataset, args.passes, args.log, args.window, args.recent_min))
    except (OSError, ValueError, KeyError, TypeError) as err:  # a missing or corrupt file: say so, no traceback
        print(f"progress unknown ({err})")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
