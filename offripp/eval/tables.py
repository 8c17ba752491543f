"""Result tables: mean +- std per method and budget, as markdown and plain text.

Light runs report final Tr(P) (lower is better); fruit3d runs the detection rate in percent
(higher is better), over our denominator (fruit voxels) and the reference's (N).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from offripp.eval.anchors import FRUIT3D_DENOMINATOR, PUBLISHED_FRUIT3D, published
from offripp.eval.paired import (PairedRow, paired_markdown, paired_rows, pairing_problem, reference_variant,
                                 summarise_pairs)
from offripp.eval.results import EpisodeResult, mean_std, rows_task

DETECTION_METRICS = ("detection_rate", "detection_rate_reference")


def summarise(rows: Sequence[EpisodeResult]) -> list[dict[str, Any]]:
    """One dict per (method, budget) in first-seen order, with mean/std of each metric
    (fruit3d groups also with the detection rates, as fractions)."""
    groups: "OrderedDict[tuple[str, float], list[EpisodeResult]]" = OrderedDict()
    for row in rows:
        groups.setdefault((row.method, row.budget), []).append(row)
    table = []
    for (method, budget), group in groups.items():
        entry: dict[str, Any] = {"method": method, "budget": budget, "episodes": len(group)}
        for metric in ("cov_trace", "rmse", "planning_time_s", "env_time_s", "steps"):
            entry[metric] = mean_std(getattr(r, metric) for r in group)
        for metric in DETECTION_METRICS:
            if all(getattr(r, metric) is not None for r in group):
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


def _percent(pair: tuple[float, float]) -> str:
    return _pm((100.0 * pair[0], 100.0 * pair[1]))


def summary_markdown(rows: Sequence[EpisodeResult], config: Any = None) -> str:
    """Markdown table of the run: final Tr(P) for light (the paper's metric; lower is
    better), detection rate for fruit3d (higher is better). The task is the config's, or
    fruit3d when the rows carry detection rates."""
    task = getattr(config, "task", None) or rows_task(rows)
    return SUMMARIES[task](rows, config)


def _light_summary_markdown(rows: Sequence[EpisodeResult], config: Any = None) -> str:
    lines = []
    pairs: list[PairedRow] = []
    problem = None
    if config is not None:
        order = getattr(config.env, "field_order", "blocked")
        which = ("the reference's own test instances" if order == "interleaved"
                 else "offripp's earlier instances, not the reference's")
        lines.append(f"Evaluation: {config.episodes} instances per budget, seed {config.seed}, "
                     f"{config.env.num_nodes} PRM nodes, k = {config.env.k}, start (0,0), destination (1,1), "
                     f"fields drawn in the {order} order ({which}).")
        lines.append("")
        problem = pairing_problem(config)
        pairs = paired_rows(rows, config)
    paired = {(s.method, s.budget): s for s in summarise_pairs(pairs)}
    lines.append("| method | budget | n | final Tr(P) | RMSE | success | planning time / traj. (s) "
                 "| GP/env update time (s) | steps | published Tr(P) | paired vs published: difference ± SE (won) |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for entry in summarise(rows):
        pair = paired.get((entry["method"], entry["budget"]))
        lines.append(
            f"| {entry['method']} | {entry['budget']:g} | {entry['episodes']} | {_pm(entry['cov_trace'])} "
            f"| {_pm(entry['rmse'], 4)} | {entry['success_rate']:.0%} | {_pm(entry['planning_time_s'], 3)} "
            f"| {_pm(entry['env_time_s'], 3)} | {entry['steps'][0]:.1f} "
            f"| {'; '.join(published(entry['method'], entry['budget'])) or '-'} "
            f"| {pair.cell() + ' vs ' + pair.label if pair else '-'} |")
    lines.append("")
    lines.append("Mean ± population std over instances. Planning time = wall time inside the planner's "
                 "reset/act; the environment's GP updates are timed separately. A failed episode "
                 "(256-decision cap) keeps its Tr(P) at the cap in the mean and counts against success.")
    paired_lines = paired_markdown(list(paired.values()), problem if config is not None and problem and
                                   any(reference_variant(m) for m in config.methods) else None)
    if paired_lines:
        lines.append("")
        lines.extend(paired_lines)
    return "\n".join(lines) + "\n"


def _fruit3d_summary_markdown(rows: Sequence[EpisodeResult], config: Any = None) -> str:
    lines = []
    if config is not None:
        f3d = config.fruit3d
        lines.append(f"Evaluation (fruit3d): {config.episodes} instances per budget, seed {config.seed}, "
                     f"{f3d.layout} layout, GP lattice {f3d.lattice_size}^3 x 4 yaws, start (0,0,0) yaw 0, "
                     "no destination; instance i is the same world for every method and budget.")
        lines.append("")
    lines.append("| method | budget | n | detection rate, % of fruit voxels | detection rate, % of N | success "
                 "| planning time / traj. (s) | GP/env update time (s) | steps | published, % of N (not ours) |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for entry in summarise(rows):
        lines.append(
            f"| {entry['method']} | {entry['budget']:g} | {entry['episodes']} | {_percent(entry['detection_rate'])} "
            f"| {_percent(entry['detection_rate_reference'])} | {entry['success_rate']:.0%} "
            f"| {_pm(entry['planning_time_s'], 3)} | {_pm(entry['env_time_s'], 3)} | {entry['steps'][0]:.1f} "
            f"| {'; '.join(published(entry['method'], entry['budget'], 'fruit3d')) or '-'} |")
    lines.append("")
    lines.append("Mean ± population std over instances. Detection rate = distinct fruit voxels inside at least "
                 "one view / fruit voxels in the world (ours, 100 % reachable); '% of N' divides the same count "
                 "by the sampled fruit count N (the reference's metric, at most ~87-91 %). Planning time = wall "
                 "time inside the planner's reset/act; the env's camera and GP updates are timed separately. "
                 "Success = the budget was used up (not cut by the decision cap).")
    lines.append("")
    lines.extend(published_fruit3d_markdown())
    return "\n".join(lines) + "\n"


# The summary table of each task's evaluation.
SUMMARIES = {"light": _light_summary_markdown, "fruit3d": _fruit3d_summary_markdown}


def published_fruit3d_markdown() -> list[str]:
    """The published fruit3d figures as a markdown table (lines), apart from any measurement."""
    budgets = sorted({anchor.budget for anchor in PUBLISHED_FRUIT3D})
    rows: "OrderedDict[tuple[str, str, str], dict[float, str]]" = OrderedDict()
    for anchor in PUBLISHED_FRUIT3D:
        rows.setdefault((anchor.label, anchor.source, anchor.protocol), {})[anchor.budget] = anchor.value()
    lines = [(f"Published figures (not measured here), detection rate in %, denominator {FRUIT3D_DENOMINATOR}; "
              "the paper's rows are its Table \"3D results\" (the denominator is the reference's, inferred), the "
              "reference's are from its repository history (sampled policy, one instance)."), "",
             "| published model | source | protocol | " + " | ".join(f"budget {b:g}" for b in budgets) + " |",
             "|---|---|---|" + "---|" * len(budgets)]
    for (label, source, protocol), cells in rows.items():
        lines.append(f"| {label} | {source} | {protocol} | " + " | ".join(cells.get(b, "-") for b in budgets) + " |")
    return lines
