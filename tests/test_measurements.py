import numpy as np
import pytest

from offripp.envs.light import path_measurements, place_measurements


def test_two_edge_route_by_hand():
    # Edge 1: length 0.5 from residual 0 -> points at 0.2 and 0.4, residual 0.1.
    p1, r1 = place_measurements([0.0, 0.0], [0.5, 0.0], 0.0, 0.2)
    np.testing.assert_allclose(p1, [[0.2, 0.0], [0.4, 0.0]], rtol=0, atol=1e-12)
    assert r1 == pytest.approx(0.1, abs=1e-12)
    # Edge 2: length 0.3; first point 0.2 - 0.1 = 0.1 in (y = 0.1). The next would be at
    # y = 0.3, the edge end, where the length ahead (0.2) is not strictly greater than 0.2:
    # no point there, residual 0.2.
    p2, r2 = place_measurements([0.5, 0.0], [0.5, 0.3], r1, 0.2)
    np.testing.assert_allclose(p2, [[0.5, 0.1]], rtol=0, atol=1e-12)
    assert r2 == pytest.approx(0.2, abs=1e-12)
    # The deferred point is taken at the start of the next edge (path length 0.8), then 1.0.
    p3, r3 = place_measurements([0.5, 0.3], [0.9, 0.3], r2, 0.2)
    np.testing.assert_allclose(p3, [[0.5, 0.3], [0.7, 0.3]], rtol=0, atol=1e-12)
    assert r3 == pytest.approx(0.2, abs=1e-12)
    # path_measurements is the same chain
    pts, res = path_measurements(np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.3]]), 0.0, 0.2)
    np.testing.assert_allclose(pts, [[0.2, 0.0], [0.4, 0.0], [0.5, 0.1]], rtol=0, atol=1e-12)
    assert res == pytest.approx(0.2, abs=1e-12)


def test_no_measurement_at_the_start():
    pts, res = place_measurements([0.3, 0.3], [0.95, 0.3], 0.0, 0.2)
    assert np.min(np.hypot(*(pts - [0.3, 0.3]).T)) == pytest.approx(0.2, abs=1e-12)
    np.testing.assert_allclose(pts, [[0.5, 0.3], [0.7, 0.3], [0.9, 0.3]], rtol=0, atol=1e-12)
    assert res == pytest.approx(0.05, abs=1e-12)


def test_edge_of_exactly_one_spacing_gives_none():
    pts, res = place_measurements([0.0, 0.0], [0.2, 0.0], 0.0, 0.2)
    assert pts.shape == (0, 2)
    assert res == 0.2


def test_short_edges_accumulate_the_residual():
    pts, res = place_measurements([0.0, 0.0], [0.12, 0.0], 0.0, 0.2)
    assert pts.shape == (0, 2) and res == pytest.approx(0.12, abs=1e-15)
    pts, res = place_measurements([0.12, 0.0], [0.12, 0.05], res, 0.2)
    assert pts.shape == (0, 2) and res == pytest.approx(0.17, abs=1e-12)
    pts, res = place_measurements([0.12, 0.05], [0.12, 0.15], res, 0.2)  # first at 0.03
    np.testing.assert_allclose(pts, [[0.12, 0.08]], rtol=0, atol=1e-12)
    assert res == pytest.approx(0.07, abs=1e-12)


def test_other_spacing_and_diagonal_edge():
    pts, res = place_measurements([0.0, 0.0], [0.3, 0.4], 0.0, 0.15)  # length 0.5
    np.testing.assert_allclose(pts, [[0.09, 0.12], [0.18, 0.24], [0.27, 0.36]], rtol=0, atol=1e-12)
    assert res == pytest.approx(0.05, abs=1e-12)


def test_random_polylines_match_arc_length_rule(ref):
    """Net effect of the residual rule: one point per spacing of path length, none at the start."""
    rng = np.random.RandomState(0)
    for _ in range(30):
        route = rng.rand(rng.randint(2, 12), 2)
        pts, res = path_measurements(route, 0.0, 0.2)
        expected = ref.measurements(route, 0.2)
        assert pts.shape == expected.shape
        np.testing.assert_allclose(pts, expected, rtol=0, atol=1e-10)
        total = np.hypot(*(route[1:] - route[:-1]).T).sum()
        assert res == pytest.approx(total - 0.2 * len(pts), abs=1e-10)
        assert 0 <= res <= 0.2 + 1e-12


def test_single_node_path_has_no_points():
    pts, res = path_measurements(np.array([[0.4, 0.4]]), 0.07)
    assert pts.shape == (0, 2) and res == 0.07
