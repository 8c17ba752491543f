import math

import numpy as np
import pytest

from offripp.envs.light import GaussianMixtureField, evaluation_grid
from offripp.envs.light.field import sample_mixture


def test_grid_is_x_major_30_by_30(ref):
    grid = evaluation_grid()
    assert grid.shape == (900, 2)
    np.testing.assert_array_equal(grid[0], [0.0, 0.0])
    np.testing.assert_array_equal(grid[-1], [1.0, 1.0])
    # index 30 i + j -> (x_i, y_j): consecutive indices change y first
    np.testing.assert_allclose(grid[1], [0.0, 1 / 29], rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid[30], [1 / 29, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid[30 * 7 + 11], [7 / 29, 11 / 29], rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid, ref.grid(), rtol=0, atol=1e-15)


def test_sigma_not_sigma_squared_single_gaussian():
    # Centre on a grid point, so the grid maximum is the peak 1 / (2 pi sx sy).
    mx, my = 14 / 29, 14 / 29
    sx, sy = 0.01, 0.02
    field = GaussianMixtureField([[mx, my]], [[sx, sy]])
    peak = 1.0 / (2 * math.pi * sx * sy)  # = 795.77...
    assert field.normaliser == pytest.approx(peak, rel=1e-12)
    # Offset 0.1 in x: quirk exponent -0.5 * 0.01 / 0.01 = -0.5 (with sigma**2 it would be -50).
    assert field([[mx + 0.1, my]])[0] == pytest.approx(math.exp(-0.5), rel=1e-12)
    # Offset 0.1 in y: -0.5 * 0.01 / 0.02 = -0.25.
    assert field([[mx, my + 0.1]])[0] == pytest.approx(math.exp(-0.25), rel=1e-12)
    # Both: -0.75.
    assert field([[mx + 0.1, my + 0.1]])[0] == pytest.approx(math.exp(-0.75), rel=1e-12)


def test_matches_reference_formula_on_random_mixture(ref):
    means, sigmas = sample_mixture(np.random.RandomState(5))
    field = GaussianMixtureField(means, sigmas)
    grid_raw = ref.field(means, sigmas, ref.grid())
    np.testing.assert_allclose(field.normaliser, grid_raw.max(), rtol=1e-12)
    np.testing.assert_allclose(field.grid_values, grid_raw / grid_raw.max(), rtol=1e-11, atol=1e-13)
    pts = np.random.RandomState(6).rand(50, 2)
    np.testing.assert_allclose(field(pts), ref.field(means, sigmas, pts) / grid_raw.max(), rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_grid_max_is_exactly_one(seed):
    field = GaussianMixtureField(*sample_mixture(np.random.RandomState(seed)))
    assert field.grid_values.max() == 1.0
    assert field(evaluation_grid()).max() == 1.0
    assert np.all(field.grid_values > 0)
    np.testing.assert_array_equal(field(evaluation_grid()), field.grid_values)


def test_off_grid_points_use_the_grid_normaliser(ref):
    # Peak between grid points: the true maximum is off-grid, so off-grid values exceed 1.
    means, sigmas = [[0.5, 0.5]], [[0.01, 0.01]]
    field = GaussianMixtureField(means, sigmas)
    grid_max = ref.field(means, sigmas, ref.grid()).max()
    peak = 1.0 / (2 * math.pi * 0.01 * 0.01)
    assert grid_max < peak
    assert field.normaliser == pytest.approx(grid_max, rel=1e-12)
    value = field([[0.5, 0.5]])[0]
    assert value == pytest.approx(peak / grid_max, rel=1e-12)
    assert value > 1.0
    # The constant does not depend on which points are evaluated later, or in what order.
    before = field([[0.3, 0.7]])[0]
    field(np.random.RandomState(0).rand(100, 2))
    assert field([[0.3, 0.7]])[0] == before
    assert field.normaliser == pytest.approx(grid_max, rel=1e-12)


def test_grid_values_indexing_matches_pointwise_evaluation():
    field = GaussianMixtureField(*sample_mixture(np.random.RandomState(9)))
    for i, j in [(0, 0), (3, 17), (29, 4), (12, 29)]:
        assert field.grid_values[30 * i + j] == pytest.approx(field([[i / 29, j / 29]])[0], rel=1e-12)


def test_sample_mixture_ranges():
    for seed in range(20):
        means, sigmas = sample_mixture(np.random.RandomState(seed))
        assert 8 <= len(means) <= 12
        assert np.all((means >= 0) & (means < 1))
        assert np.all((sigmas**2 >= 5e-5) & (sigmas**2 <= 2e-4))


@pytest.mark.parametrize("order", ["interleaved", "blocked"])
def test_sample_mixture_orders_share_the_count_and_the_distribution(order):
    """Both draw orders take the count first from the same stream (so it agrees) and keep the
    reference's ranges; they differ only in which stream positions feed which parameter."""
    for seed in range(20):
        means, sigmas = sample_mixture(np.random.RandomState(seed), order)
        assert len(means) == np.random.RandomState(seed).randint(8, 13)
        assert np.all((means >= 0) & (means < 1))
        assert np.all((sigmas**2 >= 5e-5) & (sigmas**2 <= 2e-4))


def test_sample_mixture_interleaved_is_the_reference_seed_101():
    """Seed 101 (the reference's test instance 1): 11 Gaussians, means (0.5707, 0.0285),
    (0.8339, 0.3070), (0.1899, 0.5542) first, as the public reference environment draws them
   . The interleaved order is the default."""
    means, _ = sample_mixture(np.random.RandomState(101))
    assert len(means) == 11
    np.testing.assert_allclose(means[:3], [[0.5707, 0.0285], [0.8339, 0.3070], [0.1899, 0.5542]], atol=5e-5)
    again, _ = sample_mixture(np.random.RandomState(101), "interleaved")
    np.testing.assert_array_equal(means, again)


def test_sample_mixture_rejects_an_unknown_order():
    with pytest.raises(ValueError, match="field order"):
        sample_mixture(np.random.RandomState(0), "random")


def test_invalid_field_parameters():
    with pytest.raises(ValueError):
        GaussianMixtureField([[0.5, 0.5]], [[0.0, 0.01]])
    with pytest.raises(ValueError):
        GaussianMixtureField([[0.5, 0.5]], [[0.01, 0.01], [0.01, 0.01]])
