"""Picking one model among a run's snapshots on held-out instances.

One training's models can differ a lot from one update to the next, so a model to ship is
picked on held-out instances (``offripp evaluate --seed 50``, not the protocol's seed 0, so
that the reported protocol numbers are not the ones the pick was made on). The budgets' Tr(P)
differ in scale (about 4 at budget 10, 20 at budget 6), so each candidate's mean final Tr(P)
at a budget is divided by a reference planner's on the same instances (e.g. RAOr(1)), and the
candidate with the lowest mean of these ratios over the budgets wins.

    python scripts/best_method.py runs/eval/snapshots/results.csv --reference ref/results.csv \\
        --reference-method raor:iterations=1 --prefix bc:
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Iterable

from offripp.eval.results import EpisodeResult


@dataclass(frozen=True)
class Candidate:
    """One method's held-out score: ``ratio`` is the mean over budgets of its mean Tr(P)
    divided by the reference's; ``by_budget`` the method's mean Tr(P) per budget."""

    method: str
    ratio: float
    by_budget: dict[float, float]


def _means(rows: Iterable[EpisodeResult]) -> dict[str, dict[float, float]]:
    values: dict[str, dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        values[row.method][row.budget].append(row.cov_trace)
    return {method: {budget: sum(v) / len(v) for budget, v in budgets.items()} for method, budgets in values.items()}


def rank_methods(rows: Iterable[EpisodeResult], reference: Iterable[EpisodeResult], reference_method: str,
                 prefix: str = "") -> list[Candidate]:
    """The methods of ``rows`` whose name starts with ``prefix``, best first (see the module
    docs). Every candidate must have been evaluated at exactly the reference's budgets on the
    same instances (the same episode seeds); otherwise ValueError."""
    rows, reference = list(rows), list(reference)
    if any(r.detection_rate is not None for r in rows + reference):
        raise ValueError("fruit3d results: the pick ranks by the light task's final Tr(P) (lower is better), "
                         "not by a detection rate")
    ref_rows = [r for r in reference if r.method == reference_method]
    if not ref_rows:
        raise ValueError(f"the reference results have no rows of {reference_method!r}")
    ref_means = _means(ref_rows)[reference_method]
    ref_seeds = {(r.budget, r.seed) for r in ref_rows}
    ranked = []
    for method, by_budget in _means(r for r in rows if r.method.startswith(prefix)).items():
        seeds = {(r.budget, r.seed) for r in rows if r.method == method}
        if seeds != ref_seeds:
            raise ValueError(f"{method} was evaluated on other instances than {reference_method} "
                             f"({len(seeds)} against {len(ref_seeds)} budget-seed pairs, "
                             f"{len(seeds & ref_seeds)} shared)")
        ratio = sum(by_budget[b] / ref_means[b] for b in ref_means) / len(ref_means)
        ranked.append(Candidate(method, ratio, dict(sorted(by_budget.items()))))
    if not ranked:
        raise ValueError(f"no method starting with {prefix!r} in the results")
    return sorted(ranked, key=lambda c: (c.ratio, c.method))


__all__ = ["Candidate", "rank_methods"]
