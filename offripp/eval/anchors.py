"""Published numbers to compare against (final Tr(P), mean +- std; lower is better).

Sources: the OffRIPP paper's Table I (``offripp-paper``) and the CAtNIPP repository's
result CSVs (``catnipp``; 50 instances for greedy N=400, 30 instances x 10 runs for RAOr;
population std). Keys: (method, budget).
"""

from __future__ import annotations

PUBLISHED: dict[str, dict[tuple[str, float], tuple[float, float]]] = {
    "offripp-paper": {
        ("greedy", 6.0): (73.21, 99.80), ("greedy", 8.0): (65.00, 102.84), ("greedy", 10.0): (60.46, 104.41),
        ("raor", 6.0): (49.47, 20.29), ("raor", 8.0): (19.87, 7.71), ("raor", 10.0): (12.54, 5.13),
        ("expert", 6.0): (18.48, 7.76), ("expert", 8.0): (6.96, 2.68), ("expert", 10.0): (3.73, 1.57),
        ("offripp-expert", 6.0): (23.28, 5.80), ("offripp-expert", 8.0): (7.83, 2.87), ("offripp-expert", 10.0): (3.96, 1.41),
    },
    "catnipp": {
        ("catnipp-greedy-400", 6.0): (24.75, 5.72), ("catnipp-greedy-400", 8.0): (8.47, 3.40),
        ("catnipp-greedy-400", 10.0): (4.67, 1.84),
        ("raor", 6.0): (26.80, 17.24), ("raor", 8.0): (11.17, 4.58), ("raor", 10.0): (6.28, 3.13),
    },
}

# Planning time per trajectory (s) reported by the OffRIPP paper.
PUBLISHED_PLANNING_TIME_S = {"offripp": 0.64, "bc": 0.62, "raor": 6.11}


def published(method: str, budget: float) -> list[str]:
    """Formatted published values for a method spec's base name at a budget."""
    base = method.split(":", 1)[0]
    out = []
    for source, table in PUBLISHED.items():
        if (base, float(budget)) in table:
            mean, std = table[(base, float(budget))]
            out.append(f"{mean:.2f} ± {std:.2f} ({source})")
    return out
