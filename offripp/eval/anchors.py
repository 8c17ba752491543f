"""Published numbers to compare against.

Light task (final Tr(P), mean +- std; lower is better): the OffRIPP paper's Table I
(``offripp-paper``) and the CAtNIPP repository's result CSVs (``catnipp``; 50 instances for
greedy N=400, 30 instances x 10 runs for RAOr; population std). Keys: (method, budget).

Fruit3d task (detection rate in percent; higher is better): the OffRIPP paper's Table
"3D results" (``offripp-paper``, 50 instances at budgets 6, 8, 10) and the reference
repository's own runs (``fruit3d-reference``, docs/design/fruit3d-reference.md §8). Every fruit3d figure
uses the reference's denominator N (the sampled fruit count), not our fruit-voxel count; for
the paper this is inferred (it follows the reference's evaluation and does not state it).
"""

from __future__ import annotations

from dataclasses import dataclass

# The OffRIPP paper's Table I (final Tr(P), mean ± std over its 50 instances, budgets 6, 8
# and 10), by (dataset block, row): "behaviour" is the dataset's behaviour policy,
# "ppo-offline" the offline-trained CAtNIPP row, "solver" the non-learning block.
PAPER_TABLE1: dict[tuple[str, str], tuple[tuple[float, float], ...]] = {
    ("expert", "behaviour"): ((18.48, 7.76), (6.96, 2.68), (3.73, 1.57)),
    ("expert", "ppo-offline"): ((137.5, 167.2), (125.8, 203.7), (110.3, 245.1)),
    ("expert", "bc"): ((30.84, 14.02), (9.93, 5.03), (7.02, 3.06)),
    ("expert", "offripp"): ((23.28, 5.80), (7.83, 2.87), (3.96, 1.41)),
    ("medium", "behaviour"): ((32.84, 7.98), (18.20, 5.69), (9.78, 2.25)),
    ("medium", "ppo-offline"): ((480.8, 199.2), (557.4, 207.5), (628.6, 182.7)),
    ("medium", "bc"): ((48.08, 33.02), (23.59, 19.07), (11.36, 9.47)),
    ("medium", "offripp"): ((34.47, 27.41), (17.91, 10.54), (8.10, 4.42)),
    ("greedy", "behaviour"): ((73.21, 99.80), (65.00, 102.84), (60.46, 104.41)),
    ("greedy", "ppo-offline"): ((433.1, 169.1), (517.8, 195.7), (602.9, 176.5)),
    ("greedy", "bc"): ((42.25, 27.91), (16.39, 10.27), (10.04, 5.86)),
    ("greedy", "offripp"): ((39.16, 22.42), (16.56, 12.82), (7.61, 5.75)),
    ("solver", "greedy"): ((73.21, 99.80), (65.00, 102.84), (60.46, 104.41)),
    ("solver", "raor"): ((49.47, 20.29), (19.87, 7.71), (12.54, 5.13)),
}
PAPER_TABLE1_BUDGETS = (6.0, 8.0, 10.0)


def _by_budget(cells: tuple[tuple[float, float], ...]) -> dict[float, tuple[float, float]]:
    return dict(zip(PAPER_TABLE1_BUDGETS, cells))


PUBLISHED: dict[str, dict[tuple[str, float], tuple[float, float]]] = {
    # Method spec base name -> the paper's Table I row it compares with.
    "offripp-paper": {(method, budget): cell
                      for method, key in (("greedy", ("solver", "greedy")), ("raor", ("solver", "raor")),
                                          ("expert", ("expert", "behaviour")), ("offripp-expert", ("expert", "offripp")))
                      for budget, cell in _by_budget(PAPER_TABLE1[key]).items()},
    "catnipp": {
        ("catnipp-greedy-400", 6.0): (24.75, 5.72), ("catnipp-greedy-400", 8.0): (8.47, 3.40),
        ("catnipp-greedy-400", 10.0): (4.67, 1.84),
        ("raor", 6.0): (26.80, 17.24), ("raor", 8.0): (11.17, 4.58), ("raor", 10.0): (6.28, 3.13),
    },
}

# Planning time per trajectory (s) reported by the OffRIPP paper.
PUBLISHED_PLANNING_TIME_S = {"offripp": 0.64, "bc": 0.62, "raor": 6.11}


FRUIT3D_DENOMINATOR = "N, the sampled fruit count (the reference's metric)"


@dataclass(frozen=True)
class DetectionAnchor:
    """One published fruit3d detection rate (percent, denominator N).

    ``method`` is the offripp method spec base name it compares with (``greedy``,
    ``random``), or a descriptive key for a model we do not have (``offripp-expert``);
    ``std`` is the population std over ``protocol``'s instances or runs, None for a single run.
    """

    source: str
    label: str
    method: str
    budget: float
    mean: float
    std: float | None
    protocol: str

    def value(self) -> str:
        """``mean ± std`` (just the mean for a single run)."""
        return f"{self.mean:.2f}" if self.std is None else f"{self.mean:.2f} ± {self.std:.2f}"

    def text(self) -> str:
        """The value with its source and protocol."""
        return f"{self.value()} ({self.source}, {self.protocol})"


def _paper_3d_rows() -> list[DetectionAnchor]:
    # Table "3D results" of offripp-paper.tex, (budget 6, 8, 10) per row. The greedy
    # dataset's behaviour policy is greedy planning itself, hence the key "greedy".
    table = {
        ("expert", "Behaviour policy (expert dataset)", "expert"): ((46.17, 6.94), (54.61, 6.41), (59.12, 7.82)),
        ("expert", "3D RL-based IPP, offline-trained (expert dataset)", "rl-offline-expert"):
            ((26.85, 9.86), (32.55, 10.75), (36.53, 12.40)),
        ("expert", "BC (expert dataset)", "bc-expert"): ((45.98, 7.86), (53.87, 7.12), (59.69, 7.51)),
        ("expert", "OffRIPP (expert dataset)", "offripp-expert"): ((46.60, 8.87), (55.57, 6.34), (61.48, 6.88)),
        ("medium", "Behaviour policy (medium dataset)", "medium"): ((27.32, 13.31), (32.92, 15.73), (38.55, 18.09)),
        ("medium", "3D RL-based IPP, offline-trained (medium dataset)", "rl-offline-medium"):
            ((24.31, 10.96), (30.45, 8.80), (36.21, 12.23)),
        ("medium", "BC (medium dataset)", "bc-medium"): ((16.00, 6.41), (19.86, 6.79), (20.31, 7.82)),
        ("medium", "OffRIPP (medium dataset)", "offripp-medium"): ((29.27, 11.08), (32.33, 10.20), (36.37, 11.25)),
        ("greedy", "Behaviour policy = greedy planning (greedy dataset)", "greedy"):
            ((17.29, 13.09), (17.35, 14.10), (31.02, 13.82)),
        ("greedy", "3D RL-based IPP, offline-trained (greedy dataset)", "rl-offline-greedy"):
            ((24.40, 10.63), (29.43, 11.02), (29.41, 10.26)),
        ("greedy", "BC (greedy dataset)", "bc-greedy"): ((7.64, 7.44), (11.39, 10.48), (8.72, 8.34)),
        ("greedy", "OffRIPP (greedy dataset)", "offripp-greedy"): ((25.28, 11.31), (29.71, 9.20), (36.26, 10.82)),
    }
    return [DetectionAnchor("offripp-paper", label, method, budget, mean, std, "50 instances")
            for (_, label, method), cells in table.items()
            for budget, (mean, std) in zip((6.0, 8.0, 10.0), cells)]


PUBLISHED_FRUIT3D: list[DetectionAnchor] = _paper_3d_rows() + [
    # fruit3d-reference §8: three sampled-policy runs of the reference's checkpoint on one instance (seed
    # 101, random layout): 68.27, 62.25 and 63.45 % (170, 155, 158 of N = 249).
    DetectionAnchor("fruit3d-reference", "Reference RL policy (sampled actions)", "reference-policy", 10.0,
                    64.66, 2.60, "seed-101 instance, 3 runs: 68.27, 62.25, 63.45"),
    # Not here: the 47.8 % of a uniformly random policy on the same instance
    # (fruit3d-reference §8) is a run we made of the reference's code, not a figure the
    # reference records, so it is no published anchor.
]


def published(method: str, budget: float, task: str = "light") -> list[str]:
    """Formatted published values for a method spec's base name at a budget on ``task``
    (fruit3d: detection rate in percent with the reference's denominator N)."""
    return _PUBLISHED_BY_TASK[task](method.split(":", 1)[0], float(budget))


def _published_fruit3d(base: str, budget: float) -> list[str]:
    return [anchor.text() for anchor in PUBLISHED_FRUIT3D if anchor.method == base and anchor.budget == budget]


def _published_light(base: str, budget: float) -> list[str]:
    out = []
    for source, table in PUBLISHED.items():
        if (base, float(budget)) in table:
            mean, std = table[(base, float(budget))]
            out.append(f"{mean:.2f} ± {std:.2f} ({source})")
    return out


_PUBLISHED_BY_TASK = {"light": _published_light, "fruit3d": _published_fruit3d}


# The fruit3d method keys of a Table II row (see _paper_3d_rows), by row.
_TABLE2_METHOD = {"behaviour": "{block}", "ppo-offline": "rl-offline-{block}", "bc": "bc-{block}",
                  "offripp": "offripp-{block}"}


def paper_table_cell(task: str, block: str, row: str, budget: float) -> tuple[float, float | None] | None:
    """The OffRIPP paper's (mean, std) for one cell of its Table I (``task`` "light", final
    Tr(P)) or Table II ("fruit3d", detection rate in % of N): ``block`` is the dataset
    ("expert", "medium", "greedy") or "solver", ``row`` "behaviour", "ppo-offline", "bc",
    "offripp", or a solver ("greedy", "raor"). None where the paper has no such cell."""
    if task not in _PAPER_CELL_BY_TASK:
        raise ValueError(f"the paper has no table for task {task!r}; known: {', '.join(_PAPER_CELL_BY_TASK)}")
    return _PAPER_CELL_BY_TASK[task](block, row, float(budget))


def _paper_table1_cell(block: str, row: str, budget: float) -> tuple[float, float | None] | None:
    cells = PAPER_TABLE1.get((block, row))
    return _by_budget(cells).get(budget) if cells else None


def _paper_table2_cell(block: str, row: str, budget: float) -> tuple[float, float | None] | None:
    if row not in _TABLE2_METHOD:
        return None
    method = _TABLE2_METHOD[row].format(block=block)
    for anchor in PUBLISHED_FRUIT3D:
        if anchor.source == "offripp-paper" and anchor.method == method and anchor.budget == budget:
            return anchor.mean, anchor.std
    return None


_PAPER_CELL_BY_TASK = {"light": _paper_table1_cell, "fruit3d": _paper_table2_cell}
