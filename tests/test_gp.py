import copy

import numpy as np
import pytest

from _helpers import require_module  # tests/ is on sys.path under pytest
from offripp.envs.light import GaussianMixtureField, IncrementalGP, PRMGraph, evaluation_grid, matern15
from offripp.envs.light.field import sample_mixture


@pytest.fixture(scope="module")
def field():
    return GaussianMixtureField(*sample_mixture(np.random.RandomState(11)))


@pytest.fixture(scope="module")
def targets():
    return np.vstack([np.random.RandomState(12).rand(40, 2), evaluation_grid()])


def walk_points(seed, steps=60):
    """Measurement-like points: every 0.2 along a random walk on a roadmap (ill-conditioned
    enough to be realistic, including a crossing path)."""
    from offripp.envs.light import path_measurements

    rng = np.random.RandomState(seed)
    coords = rng.rand(50, 2)
    g = PRMGraph(coords, k=8)
    node, route = 1, [1]
    for _ in range(steps):
        node = int(g.neighbors[node, rng.randint(1, 8)])
        route.append(node)
    points, _ = path_measurements(coords[route], 0.0)
    return points


def test_kernel_matches_reference(ref):
    a = np.random.RandomState(0).rand(7, 2)
    b = np.random.RandomState(1).rand(5, 2)
    np.testing.assert_allclose(matern15(a, b), ref.matern(a, b), rtol=1e-13, atol=1e-15)
    assert matern15(a[:1], a[:1])[0, 0] == 1.0


def test_prior_is_mean_zero_std_one(targets):
    gp = IncrementalGP(targets)
    np.testing.assert_array_equal(gp.mean, 0.0)
    np.testing.assert_array_equal(gp.std, 1.0)
    np.testing.assert_array_equal(gp.variance, 1.0)
    assert gp.count == 0
    gp.add(np.empty((0, 2)), np.empty(0))
    assert gp.count == 0


def test_sequential_adds_match_slow_gp(ref, field, targets):
    X = np.random.RandomState(2).rand(90, 2)  # beyond the initial capacity of 64
    y = field(X)
    gp = IncrementalGP(targets)
    for i in range(len(X)):
        gp.add(X[i : i + 1], y[i : i + 1])
        if i in (0, 9, 63, 64, 89):
            mean, var = ref.gp(X[: i + 1], y[: i + 1], targets)
            np.testing.assert_allclose(gp.mean, mean, rtol=0, atol=1e-8)
            np.testing.assert_allclose(gp.variance, var, rtol=0, atol=1e-8)
    assert gp.count == 90
    np.testing.assert_array_equal(gp.points, X)
    np.testing.assert_array_equal(gp.values, y)


def test_batch_add_equals_sequential_add(field, targets):
    X = walk_points(3)
    y = field(X)
    one = IncrementalGP(targets)
    one.add(X, y)
    seq = IncrementalGP(targets)
    for i in range(0, len(X), 3):
        seq.add(X[i : i + 3], y[i : i + 3])
    np.testing.assert_allclose(one.mean, seq.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(one.variance, seq.variance, rtol=0, atol=1e-12)


def test_matches_sklearn(field, targets):
    sk = require_module("sklearn.gaussian_process")
    from sklearn.gaussian_process.kernels import Matern

    X = walk_points(4, steps=80)
    assert len(X) > 20
    y = field(X)
    gp = IncrementalGP(targets)
    for i in range(len(X)):
        gp.add(X[i : i + 1], y[i : i + 1])
    model = sk.GaussianProcessRegressor(Matern(length_scale=0.45, nu=1.5), alpha=1e-10, optimizer=None)
    model.fit(X, y)
    mean, std = model.predict(targets, return_std=True)
    np.testing.assert_allclose(gp.mean, mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(gp.std, std, rtol=0, atol=1e-6)  # std near 0 amplifies rounding
    np.testing.assert_allclose(gp.variance, std**2, rtol=0, atol=1e-8)


def test_reset_returns_to_prior(field, targets):
    gp = IncrementalGP(targets)
    X = np.random.RandomState(5).rand(10, 2)
    gp.add(X, field(X))
    gp.reset()
    assert gp.count == 0
    np.testing.assert_array_equal(gp.mean, 0.0)
    np.testing.assert_array_equal(gp.variance, 1.0)


@pytest.mark.parametrize("offset", [0.0, 1e-12, 1e-9])
def test_coincident_points_keep_variance(offset, ref, field, targets):
    X = np.random.RandomState(6).rand(25, 2)
    gp = IncrementalGP(targets)
    gp.add(X, field(X))
    before_var, before_mean = gp.variance.copy(), gp.mean.copy()
    dup = X[[3, 17, 3]] + offset  # duplicates of earlier points, one twice
    gp.add(dup, field(dup))
    assert gp.count == 28
    assert np.all(np.isfinite(gp.mean)) and np.all(np.isfinite(gp.variance))
    assert np.all((gp.variance >= 0) & (gp.variance <= 1))
    np.testing.assert_allclose(gp.variance, before_var, rtol=0, atol=1e-8)
    np.testing.assert_allclose(gp.mean, before_mean, rtol=0, atol=1e-7)
    # Adding more distinct points afterwards still matches the textbook GP on distinct data.
    more = np.random.RandomState(7).rand(10, 2)
    gp.add(more, field(more))
    mean, var = ref.gp(np.vstack([X, more]), field(np.vstack([X, more])), targets)
    np.testing.assert_allclose(gp.variance, var, rtol=0, atol=1e-7)
    np.testing.assert_allclose(gp.mean, mean, rtol=0, atol=1e-6)


def test_retracing_an_edge_is_stable(field, targets):
    # Going back and forth along one edge puts measurements (almost) on top of each other.
    a, b = np.array([0.2, 0.3]), np.array([0.8, 0.6])
    ts = np.linspace(0.1, 0.9, 5)
    line = a + ts[:, None] * (b - a)
    gp = IncrementalGP(targets)
    gp.add(line, field(line))
    ref_var = gp.variance.copy()
    for _ in range(10):
        gp.add(line[::-1], field(line[::-1]))
    assert np.all(np.isfinite(gp.mean))
    assert np.all((gp.variance >= 0) & (gp.variance <= 1))
    np.testing.assert_allclose(gp.variance, ref_var, rtol=0, atol=1e-8)


def test_fantasized_variance_equals_actual_add(field, targets):
    X = walk_points(8)
    gp = IncrementalGP(targets)
    gp.add(X, field(X))
    snapshot = (gp.count, gp.mean.copy(), gp.variance.copy(), gp.points.copy())
    new = np.array([[0.15, 0.85], [0.5, 0.5], [0.52, 0.49], [0.9, 0.1]])
    index = np.arange(40, 40 + 900, 7)
    fantasy = gp.fantasized_variance(new, index)
    # the belief is untouched
    assert gp.count == snapshot[0]
    np.testing.assert_array_equal(gp.mean, snapshot[1])
    np.testing.assert_array_equal(gp.variance, snapshot[2])
    np.testing.assert_array_equal(gp.points, snapshot[3])
    # the same as really adding the points (with arbitrary values)
    real = copy.deepcopy(gp)
    real.add(new, np.array([5.0, -3.0, 0.2, 7.0]))
    np.testing.assert_allclose(fantasy, real.variance[index], rtol=0, atol=1e-10)
    assert np.all(fantasy <= gp.variance[index] + 1e-12)
    # no points: the current variance
    np.testing.assert_array_equal(gp.fantasized_variance(np.empty((0, 2)), index), gp.variance[index])


def test_fantasized_variance_from_prior_and_with_duplicates(ref, field, targets):
    gp = IncrementalGP(targets)
    new = np.array([[0.3, 0.3], [0.6, 0.2]])
    index = np.arange(len(targets))
    _, var = ref.gp(new, np.zeros(2), targets)
    np.testing.assert_allclose(gp.fantasized_variance(new, index), var, rtol=0, atol=1e-10)
    X = np.random.RandomState(9).rand(15, 2)
    gp.add(X, field(X))
    dup = np.vstack([X[[2, 2]], X[5] + 1e-9])
    fantasy = gp.fantasized_variance(dup, index)
    assert np.all(np.isfinite(fantasy)) and np.all(fantasy >= 0)
    np.testing.assert_allclose(fantasy, gp.variance, rtol=0, atol=1e-7)


def test_capacity_growth_beyond_64(ref, field, targets):
    X = np.random.RandomState(10).rand(150, 2)
    y = field(X)
    gp = IncrementalGP(targets)
    gp.add(X[:50], y[:50])
    gp.add(X[50:], y[50:])  # crosses 64 and 128 inside one call
    assert gp.count == 150
    np.testing.assert_array_equal(gp.points, X)
    mean, var = ref.gp(X, y, targets)
    np.testing.assert_allclose(gp.mean, mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(gp.variance, var, rtol=0, atol=1e-8)
