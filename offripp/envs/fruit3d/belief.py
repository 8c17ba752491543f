"""GP belief of the 3D fruit task over 4-D poses (docs/design/fruit3d-reference.md §4).

What is modelled: the utility of a pose, (fruit voxels in view) / (fruit voxels in the
world), as a function of (x, y, z, yaw index) with the raw yaw index used as a fourth
Euclidean coordinate (spec §9.12). Matern nu = 1.5, isotropic length scale 0.5, unit signal
variance, alpha = 1e-10, zero prior mean, no hyper-parameter fitting (scikit-learn's
``GaussianProcessRegressor(optimizer=None)`` semantics).

The high-information area is the pose lattice (``size`` evenly spaced values in [0, 1] on
x, y and z, yaw in {0, 1, 2, 3}; size 50 gives the reference's 500,000 points) where
mean + beta std >= threshold; the uncertainty trace T is the sum of the posterior variances
over it, so T0 = the number of lattice points.

Cost (spec §9.18): the lattice posterior is the :class:`~offripp.envs.light.gp.IncrementalGP`
update, O(m T) per measurement with float32 target-side arrays (the same posterior as a
refit; ~1e-6 absolute error), which stores one float32 row of T values per measurement
(2 MB per measurement at size 50, ~100-200 MB for a budget-10 episode). Node features
are predicted in float64 from the same Cholesky factor.

Exact duplicates: a yaw-only turn back to a yaw already measured at the same position
repeats an earlier pose with the same (deterministic, noise-free) utility. It is not added
to the GP: with alpha = 1e-10 the duplicate would change the posterior by O(alpha), while
its float32 update would be pure rounding noise amplified by 1 / sqrt(alpha).
"""

from __future__ import annotations

import numpy as np

from offripp.envs.light.gp import IncrementalGP

LENGTH_SCALE = 0.5
ALPHA = 1e-10
THRESHOLD = 0.4
BETA = 1.0
NUM_YAWS = 4


def pose_lattice(size: int) -> np.ndarray:
    """(size^3 * 4, 4) float64 lattice [x, y, z, yaw] (x slowest, yaw fastest)."""
    if not isinstance(size, (int, np.integer)) or size < 2:
        raise ValueError(f"lattice size must be an integer >= 2, got {size!r}")
    axis = np.linspace(0.0, 1.0, int(size))
    x, y, z, yaw = np.meshgrid(axis, axis, axis, np.arange(NUM_YAWS, dtype=np.float64), indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel(), yaw.ravel()], axis=1)


class UtilityBelief:
    """The GP over poses, its lattice summary (high-information area, trace T) and
    predictions at arbitrary poses.

    Args:
        lattice_size: points per spatial axis of the evaluation lattice.
        length_scale, alpha: GP hyper-parameters (fixed).
        threshold, beta: the high-information area is mean + beta * std >= threshold.
        dtype: float type of the lattice-side arrays (float32 default; float64 for exact checks).
    """

    def __init__(self, lattice_size: int = 50, length_scale: float = LENGTH_SCALE, alpha: float = ALPHA,
                 threshold: float = THRESHOLD, beta: float = BETA,
                 dtype: type | np.dtype = np.float32) -> None:
        self.lattice = pose_lattice(lattice_size)
        self.lattice_size = int(lattice_size)
        self.threshold = float(threshold)
        self.beta = float(beta)
        self.gp = IncrementalGP(self.lattice, length_scale, alpha, dtype=dtype)
        self.initial_trace = float(len(self.lattice))
        self.reset()

    def reset(self) -> None:
        """Back to the prior (mean 0, std 1 everywhere; T = T0)."""
        self.gp.reset()
        self.skipped_duplicates = 0
        self._summarise()

    @property
    def count(self) -> int:
        """Measurements in the GP (exact duplicates excluded)."""
        return self.gp.count

    def add(self, poses: np.ndarray, utilities: np.ndarray) -> int:
        """Condition on (M, 4) ``poses`` with their utilities; returns how many were added."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
        utilities = np.asarray(utilities, dtype=np.float64).reshape(-1)
        added = 0
        for pose, utility in zip(poses, utilities):
            if self.gp.count and np.any(np.all(self.gp.points == pose, axis=1)):
                self.skipped_duplicates += 1
                continue
            self.gp.add(pose[None, :], np.array([utility]))
            added += 1
        if added:
            self._summarise()
        return added

    def _summarise(self) -> None:
        variance = self.gp.variance
        std = np.sqrt(variance)
        self.high_info = self.gp.mean + self.beta * std >= self.threshold
        # float64 accumulation: up to 500,000 float32 terms.
        self.trace = float(variance[self.high_info].sum(dtype=np.float64))

    @property
    def high_info_count(self) -> int:
        return int(np.count_nonzero(self.high_info))

    def predict(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) float64 at (P, 4) ``poses``."""
        mean, variance = self.gp.predict(poses)
        return mean, np.sqrt(variance)
