"""Result tables: mean +- std per method and budget, as markdown and plain text."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from offripp.eval.anchors import published
from offripp.eval.runner import EpisodeResult, mean_std


def summarise(rows: Sequence[EpisodeResult]) -> list[dict[str, Any]]:
    """One dict per (method, budget) in first-seen order, with mean/std of each metric."""
    groups: "OrderedDict[tuple[str, float], list[EpisodeResult]]" = OrderedDict()
    for row in rows:
        groups.setdefault((row.method, row.budget), []).append(row)
    table = []
    for (method, budget), group in groups.items():
        entry: dict[str, Any] = {"method": method, "budget": budget, "episodes": len(group)}
        for metric in ("cov_trace", "rmse", "planning_time_s", "env_time_s", "steps"):
            entry[metric] = mean_std(getattr(r, metric) for r in group)
        entry["success_rate"] = sum(r.success for r in group) / len(group)
        table.append(entry)
    return table


@dataclass(frozen=True)
class SeedPooledCell:
    """One table cell over several training seeds: mean ± std over all their instances (as
    a single-seed cell) and each seed's own mean."""

    mean: float
    std: float
    instances: int
    seed_means: dict[int, float]

    def markdown(self) -> str:
        """``mean ± std``, plus ``[lowest-highest per-seed mean]`` when there are several seeds."""
        text = f"{self.mean:.2f} ± {self.std:.2f}"
        if len(self.seed_means) > 1:
            text += f" [{min(self.seed_means.values()):.2f}-{max(self.seed_means.values()):.2f}]"
        return text

    def seed_means_text(self) -> str:
        """Each seed's mean for a CSV cell: ``0:12.3456;1:13.0000``."""
        return ";".join(f"{seed}:{value:.4f}" for seed, value in self.seed_means.items())


def pool_seeds(traces_by_seed: Mapping[int, Sequence[float]]) -> SeedPooledCell:
    """Pool the per-instance values of each training seed into one :class:`SeedPooledCell`."""
    pooled = [value for traces in traces_by_seed.values() for value in traces]
    if not pooled:
        raise ValueError("pool_seeds needs at least one value")
    mean, std = mean_std(pooled)
    return SeedPooledCell(mean, std, len(pooled),
                          {seed: mean_std(traces)[0] for seed, traces in sorted(traces_by_seed.items())})


def _pm(pair: tuple[float, float], digits: int = 2) -> str:
    return f"{pair[0]:.{digits}f} ± {pair[1]:.{digits}f}"


def summary_markdown(rows: Sequence[EpisodeResult], config: Any = None) -> str:
    """Markdown table of the run (final Tr(P) is the paper's metric; lower is better)."""
    lines = []
    if config is not None:
        lines.append(f"Evaluation: {config.episodes} instances per budget, seed {config.seed}, "
                     f"{config.env.num_nodes} PRM nodes, k = {config.env.k}, start (0,0), destination (1,1).")
        lines.append("")
    lines.append("| method | budget | n | final Tr(P) | RMSE | success | planning time / traj. (s) "
                 "| GP/env update time (s) | steps | published Tr(P) |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for entry in summarise(rows):
        lines.append(
            f"| {entry['method']} | {entry['budget']:g} | {entry['episodes']} | {_pm(entry['cov_trace'])} "
            f"| {_pm(entry['rmse'], 4)} | {entry['success_rate']:.0%} | {_pm(entry['planning_time_s'], 3)} "
            f"| {_pm(entry['env_time_s'], 3)} | {entry['steps'][0]:.1f} "
            f"| {'; '.join(published(entry['method'], entry['budget'])) or '-'} |")
    lines.append("")
    lines.append("Mean ± population std over instances. Planning time = wall time inside the planner's "
                 "reset/act; the environment's GP updates are timed separately. A failed episode "
                 "(256-decision cap) keeps its Tr(P) at the cap in the mean and counts against success.")
    return "\n".join(lines) + "\n"
