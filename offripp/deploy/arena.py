"""The robot's arena in metres and its map onto the unit square the policies were trained on.

Every planner here was trained on roadmaps over the unit square [0, 1]^2. A square arena
(xmin, ymin, xmax, ymax) of side L = xmax - xmin = ymax - ymin metres is mapped by

    u = (x - xmin) / L,    v = (y - ymin) / L

a translation plus one uniform scale, so angles and path shapes are kept and every length
scales by 1 / L: a budget of B metres is a budget of B / L in the planners' units, the
measurement spacing (0.2 units) is 0.2 L metres and the GP length scale (0.45 units) is
0.45 L metres. On the paper's 1.5 m arena a budget of 12 m is the simulator's budget 8.

A non-square arena is refused: stretching one axis would change the distances the budget
pays for and the correlations the GP assumes, i.e. a different task from the trained one.
Plan in the largest square inside the rectangle instead (and say so), or train for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np


class DeployError(ValueError):
    """A bad input to the online planner (position, reading, arena, budget); the message
    names the field."""


# Sides may differ by rounding only (e.g. an arena computed from sensor calibration).
_SQUARE_TOLERANCE = 1e-9
# Scale limits: a side of at least 1e-6 of the coordinates' magnitude keeps ~10 significant
# digits in the unit-square coordinates; sides from 1 micrometre to 1e9 m cover any robot
# and keep every squared length finite.
MIN_SIDE, MAX_SIDE = 1e-6, 1e9
_MIN_RELATIVE_SIDE = 1e-6


def finite_point(value: Sequence[float], field: str) -> np.ndarray:
    """``value`` as a finite (2,) float64 array; DeployError naming ``field`` otherwise."""
    try:
        point = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DeployError(f"{field}: expected [x, y] numbers, got {value!r}") from None
    if point.shape != (2,):
        raise DeployError(f"{field}: expected [x, y], got shape {point.shape}")
    if not np.all(np.isfinite(point)):
        raise DeployError(f"{field}: coordinates must be finite numbers, got {point.tolist()}")
    return point


def finite_number(value: float, field: str) -> float:
    """``value`` as a finite float; DeployError naming ``field`` otherwise (booleans too)."""
    if isinstance(value, bool):
        raise DeployError(f"{field}: expected a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise DeployError(f"{field}: expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise DeployError(f"{field}: must be a finite number, got {number}")
    return number


@dataclass(frozen=True)
class Arena:
    """A square arena in metres: (xmin, ymin, xmax, ymax).

    ``margin`` (metres, default 0): positions up to this far outside are accepted and
    clipped onto the boundary (odometry drift at a wall); further out they are refused.
    """

    xmin: float
    ymin: float
    xmax: float
    ymax: float
    margin: float = 0.0

    def __post_init__(self) -> None:
        for name in ("xmin", "ymin", "xmax", "ymax", "margin"):
            object.__setattr__(self, name, finite_number(getattr(self, name), f"arena.{name}"))
        width, height = self.xmax - self.xmin, self.ymax - self.ymin
        if not (width > 0 and height > 0):
            raise DeployError(f"arena: needs xmax > xmin and ymax > ymin, got {self.bounds}")
        # An arena of +-1e308 has an infinite side (and the square check below would pass NaN).
        if not (math.isfinite(width) and math.isfinite(height)):
            raise DeployError(f"arena: the sides of {list(self.bounds)} overflow; give bounds within +-{MAX_SIDE:g} m")
        if abs(width - height) > _SQUARE_TOLERANCE * max(width, height):
            raise DeployError(
                f"arena: must be square (the policies plan on the unit square, a stretched axis would change "
                f"distances and GP correlations); got {width:g} x {height:g} m. Use a square inside it, "
                f"e.g. ({self.xmin:g}, {self.ymin:g}, {self.xmin + min(width, height):g}, "
                f"{self.ymin + min(width, height):g})")
        if self.margin < 0:
            raise DeployError(f"arena.margin: must be >= 0, got {self.margin}")
        side, magnitude = max(width, height), max(abs(v) for v in (self.xmin, self.ymin, self.xmax, self.ymax))
        if not MIN_SIDE <= side <= MAX_SIDE:
            raise DeployError(f"arena: side {side:g} m is outside [{MIN_SIDE:g}, {MAX_SIDE:g}] m")
        if side < _MIN_RELATIVE_SIDE * magnitude:
            raise DeployError(f"arena: side {side:g} m is too small for coordinates of {magnitude:g} m (under "
                              f"{_MIN_RELATIVE_SIDE:g} of them, positions would lose their digits); "
                              f"shift the origin closer to the arena")

    @classmethod
    def from_bounds(cls, bounds: Sequence[float], margin: float = 0.0) -> "Arena":
        """From ``(xmin, ymin, xmax, ymax)``."""
        try:
            values = [v for v in bounds]
        except TypeError:
            raise DeployError(f"arena: expected [xmin, ymin, xmax, ymax], got {bounds!r}") from None
        if len(values) != 4:
            raise DeployError(f"arena: expected [xmin, ymin, xmax, ymax], got {len(values)} value(s)")
        return cls(*values, margin=margin)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (self.xmin, self.ymin, self.xmax, self.ymax)

    @property
    def side(self) -> float:
        """Side length L in metres: one planner unit is L metres."""
        return self.xmax - self.xmin

    def check(self, position: Sequence[float], field: str = "position") -> np.ndarray:
        """A finite position inside the arena (within ``margin``, then clipped), metres."""
        point = finite_point(position, field)
        low = np.array([self.xmin, self.ymin])
        high = np.array([self.xmax, self.ymax])
        if np.any(point < low - self.margin) or np.any(point > high + self.margin):
            raise DeployError(f"{field}: {point.tolist()} is outside the arena {list(self.bounds)}"
                              + (f" (margin {self.margin:g} m)" if self.margin else ""))
        return np.clip(point, low, high)

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        """Metres -> planner units (the unit square)."""
        return (np.asarray(points, dtype=np.float64) - np.array([self.xmin, self.ymin])) / self.side

    def to_metres(self, points: np.ndarray) -> np.ndarray:
        """Planner units -> metres, clamped into the arena: u * L + xmin can round one ulp past
        xmax, and a waypoint the robot echoes back must pass :meth:`check`."""
        metres = np.asarray(points, dtype=np.float64) * self.side + np.array([self.xmin, self.ymin])
        return np.clip(metres, [self.xmin, self.ymin], [self.xmax, self.ymax])
