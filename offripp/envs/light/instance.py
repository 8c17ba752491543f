"""Problem instances as explicit data, so any route can be replayed and cross-checked.

An :class:`Instance` holds everything that defines an episode: the PRM node coordinates
(destination at index 0, start at index 1), the ground-truth mixture (means and per-axis
sigmas as the reference defines them, sigma = sqrt(variance)) and the budget.

JSON schema (``Instance.to_json`` / ``Instance.from_json``)::

    {"node_coords": [[x, y], ...],   # n >= 2 rows; row 0 destination, row 1 start
     "field_means": [[x, y], ...],   # G >= 1 rows
     "field_sigmas": [[sx, sy], ...],# G rows, all > 0
     "budget": 8.0,                  # > 0
     "field_order": "interleaved"}   # optional: the draw order of a sampled mixture

``field_order`` records how a sampled mixture was drawn from the seed (see
:data:`~offripp.envs.light.field.FIELD_ORDERS`): "interleaved" is the reference's order (and
:meth:`Instance.sample`'s default), "blocked" offripp's earlier order. A file without
the key was written before the version existed, i.e. with "blocked". The key is provenance:
the field itself is fully given by ``field_means`` and ``field_sigmas``, so any instance
replays the same whatever its order says.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from offripp.envs.light.field import (FIELD_ORDERS, LEGACY_FIELD_ORDER, REFERENCE_FIELD_ORDER, check_field_order,
                                      sample_mixture)


class InstanceError(ValueError):
    """An instance description is malformed."""


def evaluation_seed(base_seed: int, episode: int) -> int:
    """Seed of evaluation instance ``episode`` (0-based): the reference's 1 + 100 i with
    i = episode + 1, shifted by ``base_seed``."""
    return int(base_seed) + 1 + 100 * (int(episode) + 1)


@dataclass
class Instance:
    """One light-intensity problem: roadmap nodes, ground-truth mixture and budget.

    ``field_order`` is the draw order the mixture was sampled with (provenance, see the
    module docstring); an instance built from explicit arrays without one is taken as
    "blocked", like a file without the key."""

    node_coords: np.ndarray
    field_means: np.ndarray
    field_sigmas: np.ndarray
    budget: float
    field_order: str = LEGACY_FIELD_ORDER

    def __post_init__(self) -> None:
        self.node_coords = _as_points(self.node_coords, "node_coords")
        self.field_means = _as_points(self.field_means, "field_means")
        self.field_sigmas = _as_points(self.field_sigmas, "field_sigmas")
        if len(self.node_coords) < 2:
            raise InstanceError("node_coords needs at least the destination and the start")
        if len(self.field_means) == 0 or len(self.field_means) != len(self.field_sigmas):
            raise InstanceError("field_means and field_sigmas must be non-empty and the same length")
        if np.any(self.field_sigmas <= 0):
            raise InstanceError("field_sigmas must all be positive")
        try:
            if isinstance(self.budget, (str, bytes, bool, np.bool_)):
                raise TypeError  # float() would accept "8" and True
            self.budget = float(self.budget)
        except (TypeError, ValueError):
            raise InstanceError(f"budget must be a number, got {self.budget!r}") from None
        if not np.isfinite(self.budget) or self.budget <= 0:
            raise InstanceError(f"budget must be positive and finite, got {self.budget}")
        if self.field_order not in FIELD_ORDERS:
            raise InstanceError(f"field_order must be one of {', '.join(FIELD_ORDERS)}, got {self.field_order!r}")

    @property
    def num_nodes(self) -> int:
        return len(self.node_coords)

    @classmethod
    def sample(cls, seed: int, num_nodes: int = 400, budget: float | None = None,
               budget_range: tuple[float, float] = (6.0, 8.0),
               start: Sequence[float] | None = None,
               destination: Sequence[float] | None = None,
               field_order: str = REFERENCE_FIELD_ORDER) -> "Instance":
        """Draw an instance from ``seed`` with numpy's legacy MT19937 generator.

        Call order (as the reference): seed -> budget draw; seed -> start, destination
        (if random) and PRM points; seed -> field, drawn in ``field_order`` (default the
        reference's "interleaved": count, then mean and variances per Gaussian; "blocked":
        the order of datasets collected earlier). ``num_nodes`` counts the random PRM
        points; the graph has num_nodes + 2 nodes. A fixed ``budget`` overrides ``budget_range``.
        The roadmap and the budget do not depend on ``field_order``.
        """
        if num_nodes < 1:
            raise InstanceError(f"num_nodes must be >= 1, got {num_nodes}")
        try:
            check_field_order(field_order)
        except ValueError as err:
            raise InstanceError(str(err)) from None
        rng = np.random.RandomState(seed)
        drawn_budget = rng.uniform(*budget_range) if budget is None else budget
        rng = np.random.RandomState(seed)
        dest = np.asarray(destination, dtype=np.float64) if destination is not None else rng.rand(2)
        begin = np.asarray(start, dtype=np.float64) if start is not None else rng.rand(2)
        points = rng.rand(num_nodes, 2)
        means, sigmas = sample_mixture(np.random.RandomState(seed), field_order)
        coords = np.concatenate([dest[None, :], begin[None, :], points])
        return cls(coords, means, sigmas, drawn_budget, field_order)

    def to_dict(self) -> dict[str, Any]:
        return {
            "node_coords": self.node_coords.tolist(),
            "field_means": self.field_means.tolist(),
            "field_sigmas": self.field_sigmas.tolist(),
            "budget": self.budget,
            "field_order": self.field_order,
        }

    @classmethod
    def from_dict(cls, data: Any) -> "Instance":
        if not isinstance(data, dict):
            raise InstanceError("an instance must be a JSON object")
        missing = {"node_coords", "field_means", "field_sigmas", "budget"} - set(data)
        if missing:
            raise InstanceError(f"instance is missing the key(s): {', '.join(sorted(missing))}")
        order = data.get("field_order", LEGACY_FIELD_ORDER)  # written before the version: blocked
        if not isinstance(order, str) or order not in FIELD_ORDERS:
            raise InstanceError(f"field_order must be one of {', '.join(FIELD_ORDERS)}, got {order!r}")
        return cls(data["node_coords"], data["field_means"], data["field_sigmas"], data["budget"], order)

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def from_json(cls, path: str | Path) -> "Instance":
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise InstanceError(f"instance file not found: {path}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InstanceError(f"{path}: not valid JSON ({err})") from None
        try:
            return cls.from_dict(data)
        except InstanceError as err:
            raise InstanceError(f"{path}: {err}") from None


def _as_points(value: Any, name: str) -> np.ndarray:
    try:
        if np.asarray(value).dtype.kind not in "iuf":  # not strings, booleans or None
            raise TypeError
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InstanceError(f"{name} must be a list of [x, y] number pairs") from None
    if array.ndim != 2 or array.shape[1] != 2:
        raise InstanceError(f"{name} must be a list of [x, y] pairs, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InstanceError(f"{name} must contain only finite numbers")
    return array
