"""Ground-truth light-intensity field: a mixture of 8-12 axis-aligned 2D Gaussians.

The field follows the CAtNIPP reference definition *including its quirks*, because a
different field is a different benchmark and the published Tr(P) numbers depend on it:

* The exponent divides the squared offset by sigma, not sigma**2:
  ``exp(-0.5 * ((x - mu_x)**2 / sigma_x + (y - mu_y)**2 / sigma_y))``, while the prefactor
  is ``1 / (2 pi sigma_x sigma_y)``. Blobs are therefore wider (effective std sqrt(sigma))
  than the prefactor suggests, and narrow ones are taller.
* The field is normalised by its maximum over the 30x30 evaluation grid, and that same
  constant divides every later evaluation, so off-grid measurements may slightly exceed 1.
"""

from __future__ import annotations

import numpy as np

from offripp.config import FIELD_ORDERS, LEGACY_FIELD_ORDER, REFERENCE_FIELD_ORDER

GRID_SIZE = 30


def evaluation_grid(grid_size: int = GRID_SIZE) -> np.ndarray:
    """The (grid_size**2, 2) evaluation grid, x-major: index = grid_size * i + j."""
    axis = np.linspace(0.0, 1.0, grid_size)
    xs, ys = np.meshgrid(axis, axis, indexing="ij")
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


class GaussianMixtureField:
    """Normalised light-intensity field defined by mixture means and per-axis sigmas.

    Args:
        means: (G, 2) Gaussian centres.
        sigmas: (G, 2) per-axis sigma, i.e. the square root of the drawn variance.
    """

    def __init__(self, means: np.ndarray, sigmas: np.ndarray) -> None:
        self.means = np.asarray(means, dtype=np.float64).reshape(-1, 2)
        self.sigmas = np.asarray(sigmas, dtype=np.float64).reshape(-1, 2)
        if self.means.shape != self.sigmas.shape or len(self.means) == 0:
            raise ValueError("field needs matching, non-empty (G, 2) means and sigmas")
        if np.any(self.sigmas <= 0) or not np.all(np.isfinite(self.sigmas)):
            raise ValueError("field sigmas must be positive and finite")
        self._prefactor = 1.0 / (2.0 * np.pi * self.sigmas[:, 0] * self.sigmas[:, 1])
        self.grid = evaluation_grid()
        self.normaliser = float(self._unnormalised(self.grid).max())
        self.grid_values = self._unnormalised(self.grid) / self.normaliser

    def _unnormalised(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        offset_sq = (points[:, None, :] - self.means[None, :, :]) ** 2
        # Quirk kept on purpose: divide by sigma, not sigma**2 (see module docstring).
        exponent = -0.5 * (offset_sq / self.sigmas[None, :, :]).sum(axis=2)
        return (self._prefactor[None, :] * np.exp(exponent)).sum(axis=1)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Normalised field values at (M, 2) points."""
        return self._unnormalised(points) / self.normaliser


# How the mixture parameters are drawn from the seeded stream (the "field order"), recorded
# as a version in instance JSON, dataset manifests and evaluation configs:
#
# * "interleaved" (the reference's order, the default since offripp adopted it): the count first, then
#   for each Gaussian in turn its mean (2 numbers) and then its two variances (2 numbers).
#   ``Instance.sample(1 + 100 i, ...)`` then gives exactly the reference's test field i.
# * "blocked" (offripp's earlier order): the count, then all the means in one block,
#   then all the variances. The same distribution, different fields for the same seed.
#
# Anything that does not say which order made it (a manifest, instance file or config written
# before the version existed) was made with "blocked". The names are defined in offripp.config.

VARIANCE_RANGE = (5e-5, 2e-4)


def check_field_order(order: str) -> str:
    """``order`` if it is a known field order, else ValueError naming the known ones."""
    if order not in FIELD_ORDERS:
        raise ValueError(f"unknown field order {order!r}; choose from {', '.join(FIELD_ORDERS)}")
    return order


def sample_mixture(rng: np.random.RandomState,
                   order: str = REFERENCE_FIELD_ORDER) -> tuple[np.ndarray, np.ndarray]:
    """Draw mixture parameters: 8-12 blobs, means in [0,1)^2, per-axis variances uniform in
    [5e-5, 2e-4]; returns (means, sigmas = sqrt(variances)). ``order`` is the draw order
    (see :data:`FIELD_ORDERS`): "interleaved" draws as the reference does, mean then variances
    per Gaussian; "blocked" is offripp's earlier order (all means, then all variances)."""
    check_field_order(order)
    count = int(rng.randint(8, 13))
    if order == LEGACY_FIELD_ORDER:
        means = rng.rand(count, 2)
        variances = rng.uniform(*VARIANCE_RANGE, size=(count, 2))
    else:
        means = np.empty((count, 2))
        variances = np.empty((count, 2))
        for g in range(count):
            means[g] = rng.rand(2)
            variances[g] = rng.uniform(*VARIANCE_RANGE, size=2)
    return means, np.sqrt(variances)
