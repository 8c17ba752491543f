"""Instance-by-instance comparison with the CAtNIPP reference's published per-instance results.

The reference stores its test results per instance (``offripp/eval/published/``, copied from
its repository; see the README there): one column per test instance j + 1, drawn from seed
1 + 100 (j + 1). offripp's light evaluation draws its episode j from the same seed
(:func:`~offripp.envs.light.evaluation_seed` with base seed 0), and with the reference's draw
order (``LightConfig.field_order = "interleaved"``) it gets the same roadmap and the same light
field. On those instances our final Tr(P) and the published one pair up, and a paired
difference has a much smaller standard error than a difference of two means over different
instances (per-instance spread is 25-65% of the mean).

Which published file pairs with a method (:func:`reference_variant`):

============================================  =====================================================
offripp method                                published file (study, variant)
============================================  =====================================================
``catnipp:PATH`` (arg-max, ``mode=greedy``)   generalization ``greedy_<nodes>_<k>`` (nodes 200-800)
``catnipp:...,mode=ts`` (15 decisions per     generalization ``ts_15_<num_samples>_400_20``
rollout, 3 moves executed)                    (num_samples 4, 8, 16; 400 nodes)
``raor[:...]``                                comparison ``RAOr`` (first 30 instances, mean of
                                              the 10 published runs per instance)
============================================  =====================================================

The pairing is made only when the evaluation's instances are the reference's: light task,
base seed 0, interleaved field order, start (0, 0) and destination (1, 1) (always, on light),
and the reference's environment settings (sample length 0.2, GP length scale 0.45, threshold
0.4, beta 1, noise-free measurements, 256-decision cap). :func:`pairing_problem` names what
differs otherwise. A method without a published file (greedy planning, offline-trained
policies, sampled arg-max) has no paired columns.

Statistics per (method, budget) over the n paired instances: difference d_i = ours_i -
theirs_i (negative = we are better, Tr(P) is lower-is-better); paired mean difference
mean(d) with standard error std(d, ddof 1) / sqrt(n); instances won = #(ours_i < theirs_i);
the Pearson correlation of ours and theirs (how much of the instance-to-instance variation the
two share).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from offripp.config import LEGACY_TASK
from offripp.io import atomic_write_bytes
from offripp.planners import split_method, weights_path

PUBLISHED_DIR = Path(__file__).resolve().with_name("published")
GENERALIZATION = "generalization_analysis"
COMPARISON = "comparison_analysis"
PUBLISHED_BUDGETS = (6.0, 8.0, 10.0, 12.0)

# The reference's environment settings the published instances were run with (LightConfig names).
_REFERENCE_ENV = {"sample_length": 0.2, "length_scale": 0.45, "threshold": 0.4, "beta": 1.0,
                  "measurement_noise_std": 0.0, "max_steps": 256}


@dataclass(frozen=True)
class PublishedResults:
    """One published results file: ``values`` (runs, instances) of final Tr(P)."""

    study: str
    variant: str
    budget: float
    values: np.ndarray

    @property
    def label(self) -> str:
        return variant_label(self.variant)

    @property
    def source(self) -> str:
        """The file, relative to ``offripp/eval/published``."""
        return f"{self.study}/{file_name(self.budget, self.variant)}"

    @property
    def runs(self) -> int:
        return int(self.values.shape[0])

    @property
    def instances(self) -> int:
        return int(self.values.shape[1])

    @property
    def per_instance(self) -> np.ndarray:
        """The published value per instance (the mean over the runs when there are several)."""
        return self.values.mean(axis=0)


def file_name(budget: float, variant: str) -> str:
    return f"Budget_{float(budget):g}_{variant}_results.csv"


def variant_label(variant: str) -> str:
    """A readable name of a published variant."""
    parts = variant.split("_")
    if parts[0] == "greedy" and len(parts) == 3:
        return f"CAtNIPP greedy variant, {parts[1]} nodes"
    if parts[0] == "ts" and len(parts) == 5:
        return f"CAtNIPP trajectory sampling {parts[1]}/{parts[2]}, {parts[3]} nodes"
    return {"RAOr": "RAOr (CAtNIPP repo)", "CMAES": "CMA-ES (CAtNIPP repo)",
            "RIG_tree": "RIG-tree (CAtNIPP repo)"}.get(variant, variant)


@lru_cache(maxsize=None)
def load_published(study: str, budget: float, variant: str) -> PublishedResults | None:
    """The published results of ``variant`` at ``budget`` in ``study``; None if there is no file."""
    path = PUBLISHED_DIR / study / file_name(budget, variant)
    if not path.is_file():
        return None
    with path.open(newline="") as handle:
        rows = [[float(value) for value in row] for row in csv.reader(handle) if row]
    values = np.asarray(rows, dtype=np.float64)
    values.flags.writeable = False
    return PublishedResults(study, variant, float(budget), values)


def _method_options(method: str) -> tuple[str, dict[str, Any]]:
    try:
        return split_method(method)
    except ValueError:  # malformed options: no published variant, make_planner reports it
        return method.partition(":")[0], {}


def reference_variant(method: str, num_nodes: int = 400, k: int = 20) -> tuple[str, str] | None:
    """(study, variant) of the published file that pairs with ``method`` on ``num_nodes``-point
    roadmaps with ``k`` slots, or None (see the module docstring's table)."""
    name, options = _method_options(method)
    if name == "raor":
        return COMPARISON, "RAOr"
    if name != "catnipp":
        return None
    mode = options.get("mode", "greedy")
    if mode == "greedy":
        return GENERALIZATION, f"greedy_{num_nodes}_{k}"
    if mode == "ts" and options.get("plan_steps", 15) == 15 and options.get("execute", 3) == 3:
        return GENERALIZATION, f"ts_15_{options.get('num_samples', 4)}_{num_nodes}_{k}"
    return None


# The tasks with published per-instance results: the CAtNIPP reference's light instances.
PUBLISHED_INSTANCE_TASKS = ("light",)


def pairing_problem(config: Any) -> str | None:
    """Why the evaluation ``config`` (an EvalConfig) is not on the reference's instances, or
    None when its episode j is the reference's test instance j + 1."""
    task = getattr(config, "task", LEGACY_TASK)
    if task not in PUBLISHED_INSTANCE_TASKS:
        return f"{task} has no published per-instance results"
    env = config.env
    if env.field_order != "interleaved":
        return (f"the fields are drawn in the {env.field_order!r} order, not the reference's 'interleaved' "
                "(the instances offripp used earlier)")
    if config.seed != 0:
        return f"base seed {config.seed}: the reference's test instances are base seed 0"
    for key, value in _REFERENCE_ENV.items():
        if getattr(env, key) != value:
            return f"env.{key} = {getattr(env, key)!r}, the reference's is {value!r}"
    return None


@dataclass(frozen=True)
class PairedMetric:
    """What a within-run paired comparison compares (``offripp compare``, a table's
    ``paired.md``): an EpisodeResult field, its name in prose, the factor it is shown in (100:
    a fraction in percentage points) and whether lower is better (Tr(P)) or higher (a
    detection rate)."""

    field: str
    name: str
    scale: float = 1.0
    lower_is_better: bool = True


PAIRED_METRICS: dict[str, PairedMetric] = {
    "cov_trace": PairedMetric("cov_trace", "final Tr(P)"),
    "detection_rate": PairedMetric("detection_rate", "detection rate (% of the fruit voxels)", 100.0,
                                   lower_is_better=False),
    "detection_rate_reference": PairedMetric("detection_rate_reference", "detection rate (% of N)", 100.0,
                                             lower_is_better=False),
}


@dataclass(frozen=True)
class PairedRow:
    """One instance of one method at one budget, ours against the published value."""

    method: str
    budget: float
    episode: int
    seed: int
    ours: float
    theirs: float
    published_runs: int
    source: str
    variant: str

    @property
    def difference(self) -> float:
        return self.ours - self.theirs

    @property
    def won(self) -> bool:
        """Ours is lower (Tr(P): lower is better)."""
        return self.ours < self.theirs


@dataclass(frozen=True)
class PairedSummary:
    """The paired statistics of one (method, budget)."""

    method: str
    budget: float
    source: str
    label: str
    n: int
    ours_mean: float
    theirs_mean: float
    mean_difference: float
    standard_error: float
    won: int
    correlation: float

    def difference_text(self) -> str:
        """``Δ ± SE`` (SE "-" with one instance)."""
        se = "-" if math.isnan(self.standard_error) else f"{self.standard_error:.2f}"
        return f"{self.mean_difference:+.2f} ± {se}"

    def cell(self, won: str = " won") -> str:
        """``Δ ± SE (won/n won)`` for a table cell; ``won``: the word after the count."""
        return f"{self.difference_text()} ({self.won}/{self.n}{won})"

    def row_tail(self) -> str:
        """``n | ours | theirs | Δ ± SE | won/n | r |``: the columns every paired table ends with."""
        corr = "-" if math.isnan(self.correlation) else f"{self.correlation:.2f}"
        return (f"{self.n} | {self.ours_mean:.2f} | {self.theirs_mean:.2f} | {self.difference_text()} "
                f"| {self.won}/{self.n} | {corr} |")


def paired_rows(rows: Sequence[Any], config: Any) -> list[PairedRow]:
    """Every evaluation row (EpisodeResult) that has a published counterpart on the same
    instance; [] when the config is not on the reference's instances (:func:`pairing_problem`)."""
    if pairing_problem(config) is not None:
        return []
    out = []
    for row in rows:
        match = reference_variant(row.method, config.env.num_nodes, config.env.k)
        if match is None or float(row.budget) not in PUBLISHED_BUDGETS:
            continue
        published = load_published(match[0], float(row.budget), match[1])
        if published is None or not 0 <= row.episode < published.instances:
            continue
        out.append(PairedRow(row.method, float(row.budget), int(row.episode), int(row.seed), float(row.cov_trace),
                             float(published.per_instance[row.episode]), published.runs, published.source,
                             published.variant))
    return out


def summarise_pairs(pairs: Sequence[PairedRow], lower_is_better: bool = True) -> list[PairedSummary]:
    """One :class:`PairedSummary` per (method, budget), in first-seen order; ``won`` counts the
    instances where ours is lower (``lower_is_better``, e.g. Tr(P)) or higher (a detection rate)."""
    groups: dict[tuple[str, float], list[PairedRow]] = {}
    for pair in pairs:
        groups.setdefault((pair.method, pair.budget), []).append(pair)
    out = []
    for (method, budget), group in groups.items():
        ours = np.array([p.ours for p in group])
        theirs = np.array([p.theirs for p in group])
        diff = ours - theirs
        n = len(group)
        se = float(diff.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
        corr = float(np.corrcoef(ours, theirs)[0, 1]) if n > 2 and ours.std() > 0 and theirs.std() > 0 else float("nan")
        out.append(PairedSummary(method, budget, group[0].source, variant_label(group[0].variant), n, float(ours.mean()),
                                 float(theirs.mean()), float(diff.mean()), se,
                                 int((ours < theirs).sum() if lower_is_better else (ours > theirs).sum()), corr))
    return out


PAIRED_COLUMNS = ["method", "budget", "episode", "seed", "ours", "theirs", "difference", "won", "published_runs",
                  "source", "variant"]


def write_paired_csv(pairs: Sequence[PairedRow], path: Path) -> None:
    """paired.csv: one row per paired instance (ours, theirs, difference = ours - theirs, won)."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(PAIRED_COLUMNS)
    for p in pairs:
        writer.writerow([p.method, p.budget, p.episode, p.seed, repr(p.ours), repr(p.theirs), repr(p.difference),
                         p.won, p.published_runs, p.source, p.variant])
    atomic_write_bytes(path, text.getvalue().encode())


def paired_markdown(summaries: Sequence[PairedSummary], problem: str | None = None) -> list[str]:
    """The paired table (lines) of a light summary; a note when there is nothing to pair."""
    if problem is not None:
        return [f"No instance-by-instance comparison with the published results: {problem}."]
    if not summaries:
        return []
    lines = ["Paired with the reference's published per-instance results on the same instances "
             "(`offripp/eval/published/`; difference = ours - published, negative = ours lower; "
             "SE = std of the differences / sqrt(n); won = instances where ours is lower; r = correlation "
             "of ours and published over the instances):", "",
             "| method | budget | published | n | ours | published | difference ± SE | won | r |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines.extend(f"| {s.method} | {s.budget:g} | {s.label} | {s.row_tail()}" for s in summaries)
    return lines


def _method_key(spec: str) -> tuple[str, Any, dict[str, Any]] | None:
    """(name, resolved weights path, other options) of a learned method spec: the same
    method wherever its path is written from (relative, absolute, ``models/...``); None for
    a method without weights."""
    path = weights_path(spec)
    if path is None:
        return None
    name, options = split_method(spec)
    return name, path.resolve(), {key: value for key, value in options.items() if key != "path"}


def _find_method(methods: Sequence[str], name: str) -> str:
    """The method of a run that ``name`` means: itself, else the one that plays the same
    weights with the same options (results.csv may hold the path written another way)."""
    if name in methods:
        return name
    key = _method_key(name)
    same = [method for method in methods if key is not None and _method_key(method) == key]
    if len(same) != 1:
        raise ValueError(f"no rows of {name!r} in this run (its methods: {', '.join(sorted(methods))})")
    return same[0]


def pair_in_run(rows: Sequence[Any], method: str, against: Sequence[str], metric: str = "cov_trace") -> list[PairedRow]:
    """Every instance of ``method`` in one evaluation run (EpisodeResult rows) paired with the
    same instance (budget, episode) of the ``against`` methods of that run: ``theirs`` is their
    mean there (one method, or e.g. the medium data's five checkpoints as one behaviour), of
    the rows' ``metric`` (a lower-is-better one: ``won`` counts the instances where ours is lower).
    A method is named as in the rows or by the same weights written another way.

    Raises ValueError when a method has no rows or appears twice, an instance appears twice
    for one method, an instance of ``method`` is missing in one of ``against``, or the two
    were drawn from different seeds (they would not be compared on the same instances)."""
    if not against:
        raise ValueError("nothing to compare with: give at least one method to pair against")
    values: dict[str, dict[tuple[float, int], tuple[float, int]]] = {}
    for row in rows:
        instance = (float(row.budget), int(row.episode))
        by_instance = values.setdefault(row.method, {})
        if instance in by_instance:
            raise ValueError(f"{row.method!r} has episode {instance[1]} at budget {instance[0]:g} twice: "
                             "not one evaluation run")
        by_instance[instance] = (float(getattr(row, metric)), int(row.seed))
    method = _find_method(list(values), method)
    against = [_find_method(list(values), name) for name in against]
    if method in against or len(set(against)) != len(against):
        raise ValueError(f"each method may appear once: {method!r} against {', '.join(map(repr, against))}")
    label = against[0] if len(against) == 1 else f"mean of {len(against)} methods"
    out = []
    for (budget, episode), (ours, seed) in values[method].items():
        for name in against:
            if (budget, episode) not in values[name]:
                raise ValueError(f"{name!r} has no episode {episode} at budget {budget:g}, which {method!r} has")
            if values[name][(budget, episode)][1] != seed:
                raise ValueError(f"episode {episode} at budget {budget:g} of {name!r} has seed "
                                 f"{values[name][(budget, episode)][1]}, that of {method!r} {seed}: other instances")
        theirs = float(np.mean([values[name][(budget, episode)][0] for name in against]))
        out.append(PairedRow(method, budget, episode, seed, ours, theirs, len(against), "same run", label))
    return sorted(out, key=lambda p: (p.budget, p.episode))


def in_run_markdown(summaries: Sequence[PairedSummary], against: Sequence[str],
                    metric: PairedMetric = PAIRED_METRICS["cov_trace"]) -> list[str]:
    """The lines of a within-run paired table (:func:`pair_in_run`, :func:`summarise_pairs`)
    of ``metric``, its values already in the metric's scale."""
    better = "lower" if metric.lower_is_better else "higher"
    sign = "negative" if metric.lower_is_better else "positive"
    lines = [f"Paired on the same instances of one run against {', '.join(f'`{a}`' for a in against)}"
             + (" (their mean per instance)" if len(against) > 1 else "")
             + f", {metric.name} ({better} is better; difference = method - other, {sign} = method {better}; "
               f"SE = std of the differences / sqrt(n); won = instances where the method is {better}):", "",
             "| method | budget | n | mean (method) | mean (other) | difference ± SE | won | r |",
             "|---|---|---|---|---|---|---|---|"]
    lines.extend(f"| {s.method} | {s.budget:g} | {s.row_tail()}" for s in summaries)
    return lines
