"""Evaluation results: one row per episode (:class:`EpisodeResult`), the results.csv
format every evaluation writes and reads back, and the statistic every table reports.

The lowest module of ``offripp.eval``: the runner writes these rows, the tables, the paired
comparison and the reproduction read them.
"""

from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from offripp.io import atomic_write_bytes

RESULT_COLUMNS = ["method", "budget", "episode", "seed", "cov_trace", "rmse", "success",
                  "planning_time_s", "steps"]
# Columns only fruit3d rows fill; results.csv leaves them out when no row has them, so a
# light results.csv keeps exactly the columns it had before fruit3d existed.
FRUIT3D_COLUMNS = ["detection_rate", "detection_rate_reference", "fruits_detected", "fruit_voxels",
                   "fruits_sampled"]


@dataclass
class EpisodeResult:
    """One evaluation episode (the first nine fields are the results.csv contract).

    On fruit3d rows ``cov_trace`` is the env's GP trace T over the high-information lattice
    and ``rmse`` the reference's voxel-grid RMSE; the last five fields are set there only
    (None on light rows): ``detection_rate`` = ``fruits_detected / fruit_voxels`` (ours),
    ``detection_rate_reference`` = ``fruits_detected / fruits_sampled`` (the reference's
    denominator N), as fractions.
    """

    method: str
    budget: float
    episode: int
    seed: int
    cov_trace: float
    rmse: float
    success: bool
    planning_time_s: float
    steps: int
    env_time_s: float
    path_length: float
    remaining_budget: float
    episode_return: float
    picture: str = ""
    detection_rate: float | None = None
    detection_rate_reference: float | None = None
    fruits_detected: int | None = None
    fruit_voxels: int | None = None
    fruits_sampled: int | None = None


def write_results_csv(rows: list[EpisodeResult], path: Path) -> None:
    """results.csv: the nine contract columns first, then the extra diagnostics, then the
    fruit3d columns if any row has them (a light run's file is as it always was)."""
    names = [f.name for f in fields(EpisodeResult)]
    skip = set(RESULT_COLUMNS)
    if all(getattr(row, name) is None for row in rows for name in FRUIT3D_COLUMNS):
        skip |= set(FRUIT3D_COLUMNS)
    columns = RESULT_COLUMNS + [n for n in names if n not in skip]
    text = io.StringIO(newline="")
    # "ignore": the only fields left out are the skipped fruit3d ones, None on every row.
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow(asdict(row))
    atomic_write_bytes(path, text.getvalue().encode())


def read_results_csv(path: str | Path) -> list[EpisodeResult]:
    """Load rows written by :func:`write_results_csv` (any version: columns a file lacks,
    such as the fruit3d ones of a light run, take their defaults)."""
    casts = {f.name: f.type for f in fields(EpisodeResult)}
    rows = []
    with Path(path).open() as handle:
        for record in csv.DictReader(handle):
            values: dict[str, Any] = {}
            for key, raw in record.items():
                kind = casts[key]
                if kind.endswith(" | None"):  # an optional (fruit3d) column: empty = not set
                    if raw == "":
                        values[key] = None
                        continue
                    kind = kind.removesuffix(" | None")
                if kind in ("bool", bool):
                    values[key] = raw == "True"
                elif kind in ("int", int):
                    values[key] = int(raw)
                elif kind in ("float", float):
                    values[key] = float(raw)
                else:
                    values[key] = raw
            rows.append(EpisodeResult(**values))
    return rows


def rows_task(rows: Sequence[EpisodeResult]) -> str:
    """The task an evaluation's rows come from: fruit3d rows carry detection rates, light
    rows none."""
    return "fruit3d" if rows and rows[0].detection_rate is not None else "light"


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and population std (ddof = 0, as the published anchors)."""
    array = np.asarray(list(values), dtype=np.float64)
    return float(array.mean()), float(array.std())
