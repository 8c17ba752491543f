"""Print the held-out pick among evaluated methods (``offripp.eval.selection``): the method
name without ``--prefix`` on stdout (e.g. a snapshot's path), the ranking on stderr."""

from __future__ import annotations

import argparse
import sys

from offripp.eval.results import read_results_csv
from offripp.eval.selection import rank_methods


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="results.csv of the candidates (offripp evaluate)")
    parser.add_argument("--reference", required=True, help="results.csv holding the reference planner's rows")
    parser.add_argument("--reference-method", required=True, help="e.g. raor:iterations=1")
    parser.add_argument("--prefix", default="", help="only methods starting with this (stripped from the output)")
    args = parser.parse_args()
    ranked = rank_methods(read_results_csv(args.results), read_results_csv(args.reference),
                          args.reference_method, args.prefix)
    for candidate in ranked:
        cells = " / ".join(f"{value:.2f}" for value in candidate.by_budget.values())
        print(f"{candidate.ratio:7.3f}  {cells}  {candidate.method}", file=sys.stderr)
    print(ranked[0].method[len(args.prefix):])


if __name__ == "__main__":
    main()
