"""Incremental Gaussian-process belief with scikit-learn's semantics.

Model (CAtNIPP reference): Matern kernel with nu = 1.5 and isotropic length scale 0.45, no
signal-variance factor (prior variance 1), ``alpha`` = 1e-10 added to the training
covariance diagonal, prior mean 0, no hyper-parameter fitting. Predictions are the latent
mean and standard deviation at a fixed set of target points (graph nodes and the grid),
or, through :meth:`IncrementalGP.predict`, at any other points.

Points can have any dimension d (2 for the light task, 4 for the fruit3d poses). The
target-side arrays (kernel to the targets, projections, mean, variance) can be float32
(``dtype``) for very large target sets such as fruit3d's 500,000-point lattice; the
measurement-side factor and everything of the default float64 path are float64, and the
2-D float64 path computes exactly what it always did.

Instead of refitting on every step, each new measurement appends one row to the Cholesky
factor L of K(X, X) + alpha I, and one row to V = L^-1 K(X, targets). Then
``mean = V^T L^-1 y`` and ``var = 1 - sum(V**2, axis=0)`` are updated in O(m T) per point.

Jitter policy: the new diagonal entry of L is the Schur complement
``s = 1 + alpha - l.l``; exactly, s >= alpha always holds, but when a point (almost)
coincides with an earlier one rounding can push s to or below zero. We clamp
``s = max(s, alpha)``, the smallest value exact arithmetic allows, so the update never fails
and a duplicate measurement adds (essentially) no information, as it should. Predicted
variances are clipped at 0, as scikit-learn does.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.linalg.blas import dtrsv

LENGTH_SCALE = 0.45
ALPHA = 1e-10
_SQRT3 = np.sqrt(3.0)


def matern15(a: np.ndarray, b: np.ndarray, length_scale: float = LENGTH_SCALE) -> np.ndarray:
    """Matern nu = 1.5 kernel matrix between (A, d) and (B, d) points."""
    diff = np.asarray(a, dtype=np.float64)[:, None, :] - np.asarray(b, dtype=np.float64)[None, :, :]
    scaled = _SQRT3 * np.sqrt((diff * diff).sum(axis=2)) / length_scale
    return (1.0 + scaled) * np.exp(-scaled)


class IncrementalGP:
    """GP posterior at fixed target points, updated one measurement at a time.

    Args:
        targets: (T, d) points where mean and variance are maintained.
        length_scale: Matern length scale.
        alpha: value added to the training covariance diagonal (scikit-learn's ``alpha``).
        dtype: float type of the target-side arrays (``mean``, the variance, the stored
            projections). float32 halves memory and time for very large target sets, at
            ~1e-6 absolute error; the measurement-side Cholesky factor stays float64.
    """

    def __init__(self, targets: np.ndarray, length_scale: float = LENGTH_SCALE, alpha: float = ALPHA,
                 dtype: type | np.dtype = np.float64) -> None:
        self.targets = np.asarray(targets, dtype=np.float64)
        if self.targets.ndim != 2 or self.targets.shape[1] < 1:
            raise ValueError(f"targets must have shape (T, d), got {self.targets.shape}")
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
        self.dim = self.targets.shape[1]
        # One contiguous array per coordinate: the kernel to the targets is then built
        # coordinate by coordinate without a (M, T, d) temporary.
        self._target_columns = [np.ascontiguousarray(self.targets[:, c], dtype=self.dtype)
                                for c in range(self.dim)]
        self.length_scale = float(length_scale)
        self.alpha = float(alpha)
        self.reset()

    def reset(self) -> None:
        """Forget all measurements (back to the prior: mean 0, variance 1)."""
        capacity = 64
        self._x = np.empty((capacity, self.dim))
        self._y = np.empty(capacity)
        self._chol = np.zeros((capacity, capacity))
        self._whitened_y = np.empty(capacity)
        self._proj = np.empty((capacity, len(self.targets)), dtype=self.dtype)
        self.count = 0
        self.mean = np.zeros(len(self.targets), dtype=self.dtype)
        self._var = np.ones(len(self.targets), dtype=self.dtype)

    @property
    def points(self) -> np.ndarray:
        """(m, d) measurement locations so far."""
        return self._x[: self.count]

    @property
    def values(self) -> np.ndarray:
        """(m,) measured values so far."""
        return self._y[: self.count]

    @property
    def variance(self) -> np.ndarray:
        """Posterior latent variance at the targets, clipped at 0."""
        return np.maximum(self._var, 0.0)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.variance)

    def _matern_to_targets(self, points: np.ndarray) -> np.ndarray:
        """(M, T) kernel from points to all targets, per coordinate (no (M, T, d) temporary)."""
        points = points.astype(self.dtype, copy=False)
        columns = self._target_columns
        diff = points[:, 0:1] - columns[0][None, :]
        squared = diff * diff
        for c in range(1, self.dim):
            diff = points[:, c : c + 1] - columns[c][None, :]
            squared += diff * diff
        scaled = np.sqrt(squared, out=squared)
        scaled *= _SQRT3 / self.length_scale
        return (1.0 + scaled) * np.exp(-scaled)

    def _grow(self) -> None:
        capacity = 2 * len(self._x)
        for name in ("_x", "_y", "_whitened_y", "_proj"):
            old = getattr(self, name)
            new = np.empty((capacity,) + old.shape[1:], dtype=old.dtype)
            new[: self.count] = old[: self.count]
            setattr(self, name, new)
        chol = np.zeros((capacity, capacity))
        chol[: self.count, : self.count] = self._chol[: self.count, : self.count]
        self._chol = chol

    def add(self, points: np.ndarray, values: np.ndarray) -> None:
        """Condition on measurements ``values`` taken at (M, d) ``points``, in order."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, self.dim)
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if len(points) == 0:
            return
        target_cov = self._matern_to_targets(points)
        # In _update_targets, scalars and the new factor row are cast to the target dtype so
        # that float32 targets stay float32 (a float64 operand would upcast (m, T) products).
        for i in range(len(points)):
            if self.count == len(self._x):
                self._grow()
            m = self.count
            point = points[i]
            if m:
                offset = self._x[:m] - point
                scaled = _SQRT3 * np.sqrt((offset * offset).sum(axis=1)) / self.length_scale
                cross = (1.0 + scaled) * np.exp(-scaled)
                # Raw BLAS triangular solve: same result as scipy's solve_triangular, without
                # its ~7 us wrapper overhead on this hot path. The C-order factor's transpose
                # is a Fortran-order *upper* matrix U = L^T (no copy); solve U^T x = cross.
                lower = dtrsv(self._chol[:m, :m].T, cross, lower=0, trans=1)
                schur = 1.0 + self.alpha - lower @ lower
            else:
                lower = np.empty(0)
                schur = 1.0 + self.alpha
            diag = np.sqrt(max(schur, self.alpha))  # jitter policy, see module docstring
            whitened = (values[i] - lower @ self._whitened_y[:m]) / diag
            self._update_targets(m, target_cov[i], lower, diag, whitened)
            self._chol[m, :m] = lower
            self._chol[m, m] = diag
            self._whitened_y[m] = whitened
            self._x[m] = point
            self._y[m] = values[i]
            self.count = m + 1

    def _update_targets(self, m: int, target_cov: np.ndarray, lower: np.ndarray, diag: float,
                        whitened: float) -> None:
        """The target side of adding measurement ``m``: store its projection row
        ``(k(x_m, targets) - lower @ proj[:m]) / diag`` and update the mean and the variance
        (a hook: the fruit3d lattice GP does the same arithmetic in place)."""
        cast = self.dtype.type
        proj = (target_cov - lower.astype(self.dtype, copy=False) @ self._proj[:m]) / cast(diag)
        self._proj[m] = proj
        self.mean += proj * cast(whitened)
        self._var -= proj * proj

    def fantasized_variance(self, points: np.ndarray, target_index: np.ndarray) -> np.ndarray:
        """Posterior variance at ``targets[target_index]`` if measurements were also taken at
        ``points`` (values are irrelevant for the variance). The belief is not modified.

        Used by planners to score candidate routes ("measurement off" updates).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, self.dim)
        base = self.variance[target_index]
        if len(points) == 0:
            return base
        m = self.count
        new_cov = matern15(points, self.targets[target_index], self.length_scale)
        schur = matern15(points, points, self.length_scale)
        if m:
            lower = solve_triangular(self._chol[:m, :m], matern15(self._x[:m], points, self.length_scale),
                                     lower=True, check_finite=False)
            schur -= lower.T @ lower
            new_cov -= lower.T @ self._proj[:m][:, target_index]
        # Same policy as add(): the smallest jitter that makes the factorisation succeed,
        # starting at alpha and growing tenfold (needed only for coinciding points).
        jitter = self.alpha
        while True:
            try:
                factor = cho_factor(schur + jitter * np.eye(len(points)), lower=True, check_finite=False)
                break
            except np.linalg.LinAlgError:
                jitter *= 10.0
                if jitter > 1e-2:
                    raise
        reduction = (new_cov * cho_solve(factor, new_cov, check_finite=False)).sum(axis=0)
        return np.maximum(base - reduction, 0.0)

    def predict(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior latent (mean, variance) at arbitrary (P, d) ``points``, float64.

        The same posterior as the maintained targets (same factor, same jitter), computed
        from scratch: O(m^2 P). Used where the query points change every step (fruit3d's
        resampled graph). Variances are clipped at 0.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, self.dim)
        m = self.count
        if m == 0:
            return np.zeros(len(points)), np.ones(len(points))
        lower = solve_triangular(self._chol[:m, :m], matern15(self._x[:m], points, self.length_scale),
                                 lower=True, check_finite=False)
        mean = lower.T @ self._whitened_y[:m]
        variance = 1.0 - (lower * lower).sum(axis=0)
        return mean, np.maximum(variance, 0.0)
