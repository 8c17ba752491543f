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

:class:`LatticeGP` is that update specialised to the tensor lattice, with the same
floating-point operations in the same order, so its mean, variance, high-information area
and T are bit-identical to the general :class:`~offripp.envs.light.gp.IncrementalGP` on the
materialised lattice (``offripp.bench.reference_fruit3d`` keeps that one as the reference;
tested): the squared distances to the lattice are sums of per-axis squares, built by
broadcasting 3 x 50 + 4 values instead of four (M, T) differences, and the kernel is
evaluated once per distinct squared yaw distance; every elementwise step of an update
writes into buffers kept for the env's lifetime instead of fresh 2 MB arrays; the lattice
itself (16 MB) is materialised only if asked for. What remains, the (m, T) matrix-vector
product per measurement and the kernel's sqrt and exp, is the posterior itself
(benchmarks/README.md, "Fruit3d").

Exact duplicates: a yaw-only turn back to a yaw already measured at the same position
repeats an earlier pose with the same (deterministic, noise-free) utility. It is not added
to the GP: with alpha = 1e-10 the duplicate would change the posterior by O(alpha), while
its float32 update would be pure rounding noise amplified by 1 / sqrt(alpha).
"""

from __future__ import annotations

import functools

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


class LatticeGP(IncrementalGP):
    """:class:`~offripp.envs.light.gp.IncrementalGP` whose targets are the pose lattice of
    :func:`pose_lattice`, bit-identical to it, faster (module docstring).

    The lattice is implicit: ``targets`` materialises it on first use only (planners'
    ``fantasized_variance``, tests). All target-side buffers (projections, mean, variance,
    kernel row, work row) are allocated once and reused by every :meth:`reset`.
    """

    def __init__(self, size: int, length_scale: float = LENGTH_SCALE, alpha: float = ALPHA,
                 dtype: type | np.dtype = np.float32) -> None:
        if not isinstance(size, (int, np.integer)) or size < 2:
            raise ValueError(f"lattice size must be an integer >= 2, got {size!r}")
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
        self.size = int(size)
        self.dim = 4
        self.num_targets = self.size**3 * NUM_YAWS
        self.length_scale = float(length_scale)
        self.alpha = float(alpha)
        # The values of the general GP's float32 target columns: the lattice axis cast once.
        self._axis = np.linspace(0.0, 1.0, self.size).astype(self.dtype)
        self._yaws = np.arange(NUM_YAWS, dtype=np.float64).astype(self.dtype)
        # The general GP scales by this float64 scalar in place (a float64 multiply rounded
        # to the target dtype); the same scalar keeps the same rounding.
        self._scale = np.sqrt(3.0) / self.length_scale
        self._proj = None
        self.reset()

    @functools.cached_property
    def targets(self) -> np.ndarray:
        """(T, 4) float64 lattice, materialised on first use."""
        return pose_lattice(self.size)

    def reset(self) -> None:
        """Back to the prior; the buffers (grown capacity included) are kept."""
        self.count = 0
        if self._proj is None:
            capacity = 64
            self._x = np.empty((capacity, self.dim))
            self._y = np.empty(capacity)
            self._chol = np.zeros((capacity, capacity))
            self._whitened_y = np.empty(capacity)
            self._proj = np.empty((capacity, self.num_targets), dtype=self.dtype)
            self.mean = np.zeros(self.num_targets, dtype=self.dtype)
            self._var = np.ones(self.num_targets, dtype=self.dtype)
            self._kernel = np.empty((1, self.num_targets), dtype=self.dtype)
            self._work = np.empty(self.num_targets, dtype=self.dtype)
            # Yaw-major scratch of the kernel: one column of size^3 per distinct yaw distance.
            self._columns = np.empty((NUM_YAWS, self.size**3), dtype=self.dtype)
            self._exp = np.empty((NUM_YAWS, self.size**3), dtype=self.dtype)
        else:
            # Only the factor's lower triangle up to count is ever read, zeroed as at creation.
            self._chol.fill(0.0)
            self.mean.fill(0)
            self._var.fill(1)

    def variance_into(self, out: np.ndarray) -> np.ndarray:
        """:attr:`variance` (clipped at 0) written into ``out``."""
        return np.maximum(self._var, 0.0, out=out)

    def _matern_to_targets(self, points: np.ndarray) -> np.ndarray:
        """(M, T) kernel rows, in a buffer reused by the next call (``add`` reads them at once)."""
        points = points.astype(self.dtype, copy=False)
        if len(points) > len(self._kernel):
            self._kernel = np.empty((len(points), self.num_targets), dtype=self.dtype)
        for point, row in zip(points, self._kernel):
            # ((dx^2 + dy^2) + dz^2) + dyaw^2 in the target dtype: the general GP's sum of
            # per-coordinate squares, in its order, from 3 x 50 + 4 distinct terms.
            sx, sy, sz, syaw = (diff * diff for diff in (point[0] - self._axis, point[1] - self._axis,
                                                           point[2] - self._axis, point[3] - self._yaws))
            sxyz = ((sx[:, None] + sy[None, :])[:, :, None] + sz[None, None, :]).reshape(-1)
            # Lattice yaws at the same squared yaw distance (yaw 0 and 2 seen from yaw 1) have
            # equal squared distances, hence equal kernel values: computed once per distinct
            # value, yaw-major and contiguous, then interleaved into the row.
            distinct, which = np.unique(syaw, return_inverse=True)
            columns = self._columns[: len(distinct)]
            np.add(sxyz[None, :], distinct[:, None], out=columns)
            # (1 + s) exp(-s) with s = sqrt(squared) * sqrt(3) / length_scale, as the general GP.
            exp = self._exp[: len(distinct)]
            np.sqrt(columns, out=columns)
            np.multiply(columns, self._scale, out=columns)
            np.negative(columns, out=exp)
            np.exp(exp, out=exp)
            np.add(columns, 1.0, out=columns)
            np.multiply(columns, exp, out=columns)
            by_yaw = row.reshape(-1, NUM_YAWS)
            for yaw in range(NUM_YAWS):
                by_yaw[:, yaw] = columns[which[yaw]]
        return self._kernel[: len(points)]

    def _update_targets(self, m: int, target_cov: np.ndarray, lower: np.ndarray, diag: float,
                        whitened: float) -> None:
        """The general GP's target update, written in place: the projection row straight into
        its slot, products into the work row."""
        cast = self.dtype.type
        row = self._proj[m]
        work = self._work
        if m:
            np.matmul(lower.astype(self.dtype, copy=False), self._proj[:m], out=work)
            np.subtract(target_cov, work, out=row)
        else:
            row[:] = target_cov  # minus the empty product's zeros
        np.divide(row, cast(diag), out=row)
        np.multiply(row, cast(whitened), out=work)
        np.add(self.mean, work, out=self.mean)
        np.multiply(row, row, out=work)
        np.subtract(self._var, work, out=self._var)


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
        self.gp = LatticeGP(lattice_size, length_scale, alpha, dtype=dtype)
        self.lattice_size = int(lattice_size)
        self.threshold = float(threshold)
        self.beta = float(beta)
        self.initial_trace = float(self.gp.num_targets)
        self._variance = np.empty(self.gp.num_targets, dtype=self.gp.dtype)
        self._level = np.empty(self.gp.num_targets, dtype=self.gp.dtype)
        self.reset()

    @property
    def lattice(self) -> np.ndarray:
        """(size^3 * 4, 4) float64 pose lattice (:func:`pose_lattice`)."""
        return self.gp.targets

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
        # mean + beta std >= threshold, T = sum of the variances there: the same operations
        # as on fresh arrays, into the kept buffers (x * 1.0 == x, so beta 1 skips a pass).
        variance = self.gp.variance_into(self._variance)
        level = np.sqrt(variance, out=self._level)
        if self.beta != 1.0:
            np.multiply(level, self.beta, out=level)
        np.add(self.gp.mean, level, out=level)
        self.high_info = level >= self.threshold
        # float64 accumulation: up to 500,000 float32 terms.
        self.trace = float(variance[self.high_info].sum(dtype=np.float64))

    @property
    def high_info_count(self) -> int:
        return int(np.count_nonzero(self.high_info))

    def predict(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) float64 at (P, 4) ``poses``."""
        mean, variance = self.gp.predict(poses)
        return mean, np.sqrt(variance)
