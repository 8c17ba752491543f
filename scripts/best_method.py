"""Print the held-out pick among evaluated methods (``offripp.eval.selection``): the method
name without ``--prefix`` on stdout (e.g. a snapshot's path), the ranking on stderr.

With ``--copy-to DIR`` the pick (a checkpoint file, or a run folder's ``model.pt``) is also
copied to ``DIR/model.pt`` (atomically), beside ``DIR/pick.json``: where it came from, its
SHA-256, its held-out Tr(P) per budget and the ranking it won. Only a snapshot or a finished
model is copied, never the resumable checkpoint of an unfinished training. A folder that
holds a pick already is left alone: its pick is kept once made (the data of a later round
name its weights), and stdout then names the kept pick's source.

With ``--must-beat PICK_JSON`` (another pick's record, ranked against the same reference) the
winner is copied only if its ratio is lower than that pick's; otherwise nothing is copied and
stdout names the other pick's source: a round whose training made the student worse keeps
the student it started from."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from offripp.eval.results import read_results_csv
from offripp.eval.selection import Candidate, rank_methods
from offripp.io import atomic_write_bytes, sha256_file
from offripp.nets.checkpoint import load_checkpoint, training_finished


def checkpoint_file(method_path: str) -> Path:
    """The checkpoint a method names: the file itself, or a run folder's ``model.pt``."""
    source = Path(method_path)
    return source / "model.pt" if source.is_dir() else source


def copy_pick(ranked: list[Candidate], prefix: str, results: str, reference_method: str, folder: Path) -> None:
    """Copy the winner of ``ranked`` to ``folder/model.pt`` and describe it in ``folder/pick.json``
    (written last: a folder without it holds no pick yet)."""
    checkpoint = checkpoint_file(ranked[0].method[len(prefix):])
    payload = load_checkpoint(checkpoint)
    if not (payload.get("snapshot") or training_finished(payload)):
        raise SystemExit(f"{checkpoint} is the checkpoint of an unfinished training, not a model to pick; "
                         "evaluate its snapshots (or let it finish)")
    atomic_write_bytes(folder / "model.pt", checkpoint.read_bytes())
    record = {
        "source": str(checkpoint), "sha256": sha256_file(folder / "model.pt"),
        "held_out_results": results, "held_out_cov_trace": {f"{b:g}": v for b, v in ranked[0].by_budget.items()},
        "rule": f"lowest mean over budgets of Tr(P) / {reference_method}'s on the same held-out instances",
        "ranking": [{"method": c.method, "ratio": c.ratio} for c in ranked],
    }
    atomic_write_bytes(folder / "pick.json", (json.dumps(record, indent=2) + "\n").encode())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="results.csv of the candidates (offripp evaluate)")
    parser.add_argument("--reference", required=True, help="results.csv holding the reference planner's rows")
    parser.add_argument("--reference-method", required=True, help="e.g. raor:iterations=1")
    parser.add_argument("--prefix", default="", help="only methods starting with this (stripped from the output)")
    parser.add_argument("--copy-to", type=Path, metavar="DIR",
                        help="also copy the pick to DIR/model.pt with DIR/pick.json (kept if DIR has a pick)")
    parser.add_argument("--must-beat", type=Path, metavar="PICK_JSON",
                        help="with --copy-to: copy only a winner with a lower ratio than this pick.json's")
    args = parser.parse_args()
    if args.must_beat is not None and args.copy_to is None:
        parser.error("--must-beat says when --copy-to copies: give both")
    rival = json.loads(args.must_beat.read_text()) if args.must_beat is not None else None  # the pick to beat
    ranked = rank_methods(read_results_csv(args.results), read_results_csv(args.reference),
                          args.reference_method, args.prefix)
    for candidate in ranked:
        cells = " / ".join(f"{value:.2f}" for value in candidate.by_budget.values())
        print(f"{candidate.ratio:7.3f}  {cells}  {candidate.method}", file=sys.stderr)
    best = ranked[0].method[len(args.prefix):]
    if args.copy_to is not None:
        record = args.copy_to / "pick.json"
        if record.is_file():
            kept = json.loads(record.read_text())["source"]
            if Path(kept) != checkpoint_file(best):
                print(f"{args.copy_to} keeps its pick {kept}; this ranking's winner is {best}", file=sys.stderr)
            best = kept
        elif rival is not None and not ranked[0].ratio < rival["ranking"][0]["ratio"]:
            print(f"{best} ({ranked[0].ratio:.3f}) does not beat {args.must_beat} "
                  f"({rival['ranking'][0]['ratio']:.3f}): nothing copied", file=sys.stderr)
            best = rival["source"]
        else:
            copy_pick(ranked, args.prefix, args.results, args.reference_method, args.copy_to)
    print(best)


if __name__ == "__main__":
    main()
