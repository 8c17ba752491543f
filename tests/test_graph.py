import numpy as np
import pytest

from scipy.sparse.linalg import ArpackNoConvergence

from offripp.envs.light import UNREACHABLE, PRMGraph
from offripp.envs.light import graph as graph_module
from offripp.envs.light.graph import SPARSE_EIGEN_MIN_NODES


def random_coords(n, seed=0):
    return np.random.RandomState(seed).rand(n, 2)


@pytest.fixture(scope="module")
def graph():
    return PRMGraph(random_coords(60, seed=1), k=10)


def test_neighbour_table_matches_brute_force_knn(graph, ref):
    assert graph.neighbors.shape == (60, 10)
    assert graph.neighbors.dtype == np.int64
    neighbors, lengths = ref.knn(graph.coords, 10)
    np.testing.assert_array_equal(graph.neighbors, neighbors)
    np.testing.assert_allclose(graph.edge_lengths, lengths, rtol=0, atol=1e-12)


def test_slot_zero_is_self(graph):
    np.testing.assert_array_equal(graph.neighbors[:, 0], np.arange(graph.num_nodes))
    np.testing.assert_array_equal(graph.edge_lengths[:, 0], 0.0)
    assert np.all(graph.edge_lengths[:, 1:] > 0)


def test_rows_sorted_by_distance(graph):
    d = np.hypot(*(graph.coords[graph.neighbors] - graph.coords[:, None, :]).transpose(2, 0, 1))
    np.testing.assert_allclose(graph.edge_lengths, d, rtol=0, atol=1e-12)
    assert np.all(np.diff(d, axis=1) >= 0)
    # every node outside a row is at least as far as the row's farthest member
    all_d = np.hypot(*(graph.coords[None, :, :] - graph.coords[:, None, :]).transpose(2, 0, 1))
    for i in range(graph.num_nodes):
        outside = np.setdiff1d(np.arange(graph.num_nodes), graph.neighbors[i])
        assert all_d[i, outside].min() >= d[i, -1]


def test_graph_is_directed_not_symmetrised(graph):
    n = graph.num_nodes
    adj = np.zeros((n, n), dtype=bool)
    adj[np.repeat(np.arange(n), 9), graph.neighbors[:, 1:].ravel()] = True
    asymmetric = np.argwhere(adj & ~adj.T)
    assert len(asymmetric) > 0
    i, j = asymmetric[0]
    assert j in graph.neighbors[i] and i not in graph.neighbors[j]
    # shortest path along a one-way edge may be shorter than the way back
    assert graph.shortest[i, j] == pytest.approx(np.hypot(*(graph.coords[j] - graph.coords[i])), abs=1e-12)
    assert graph.shortest[j, i] > graph.shortest[i, j]


def test_outlier_has_only_outgoing_edges():
    rng = np.random.RandomState(3)
    cluster = 0.1 + 0.05 * rng.rand(8, 2)
    coords = np.vstack([[[0.9, 0.9]], cluster])  # node 0 is far from the cluster
    g = PRMGraph(coords, k=4)
    for j in g.neighbors[0, 1:]:
        assert 0 not in g.neighbors[j]
    assert np.all(g.shortest[1:, 0] == UNREACHABLE)
    assert np.all(g.shortest[0, 1:] < UNREACHABLE)


def test_shortest_paths_equal_floyd_warshall(graph, ref):
    expected = ref.floyd_warshall(graph.coords, graph.neighbors)
    np.testing.assert_allclose(graph.shortest, expected, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(np.diag(graph.shortest), 0.0)


def test_unreachable_is_1000_for_isolated_clusters(ref):
    rng = np.random.RandomState(4)
    a = 0.05 + 0.1 * rng.rand(6, 2)
    b = 0.85 + 0.1 * rng.rand(6, 2)
    coords = np.vstack([a[:1], b[:1], a[1:], b[1:]])  # node 0 in cluster a, node 1 in cluster b
    g = PRMGraph(coords, k=4)
    in_a = np.array([0] + list(range(2, 7)))
    in_b = np.array([1] + list(range(7, 12)))
    assert np.all(g.shortest[np.ix_(in_a, in_b)] == UNREACHABLE)
    assert np.all(g.shortest[np.ix_(in_b, in_a)] == UNREACHABLE)
    # (within a cluster, k = 4 can also leave a node unreachable; the reference decides)
    np.testing.assert_allclose(g.shortest, ref.floyd_warshall(coords, g.neighbors), rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="unreachable"):
        g.shortest_path(1, 0)


def test_shortest_path_sequence_matches_distance(graph):
    rng = np.random.RandomState(7)
    for _ in range(30):
        s, t = rng.randint(graph.num_nodes, size=2)
        path = graph.shortest_path(int(s), int(t))
        assert path[0] == s and path[-1] == t
        length = 0.0
        for a, b in zip(path[:-1], path[1:]):
            assert b in graph.neighbors[a][1:], "consecutive path nodes must be a directed edge"
            length += np.hypot(*(graph.coords[b] - graph.coords[a]))
        assert length == pytest.approx(graph.shortest[s, t], abs=1e-10)
    assert graph.shortest_path(5, 5) == [5]


def test_slot_of(graph):
    j = int(graph.neighbors[3, 4])
    assert graph.slot_of(3, j) == 4
    outsider = next(x for x in range(graph.num_nodes) if x not in graph.neighbors[3])
    with pytest.raises(ValueError, match="not an edge"):
        graph.slot_of(3, outsider)


def test_k_larger_than_n_raises():
    with pytest.raises(ValueError, match="k = 20.*10"):
        PRMGraph(random_coords(10), k=20)


def test_duplicate_coordinates_raise():
    coords = random_coords(30)
    coords[7] = coords[12]
    with pytest.raises(ValueError, match="duplicate"):
        PRMGraph(coords, k=5)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="shape"):
        PRMGraph(np.zeros((10, 3)), k=3)


def test_arrays_are_read_only(graph):
    with pytest.raises(ValueError):
        graph.shortest[0, 1] = 0.0


# ---------------------------------------------------------------- positional encoding
def laplacian(g):
    n = g.num_nodes
    adj = np.zeros((n, n))
    for i in range(n):
        adj[i, g.neighbors[i, 1:]] = 1.0
    return np.eye(n) - adj / np.sqrt(g.k - 1)


def test_positional_encoding_shape_and_determinism(graph):
    enc = graph.positional_encoding
    assert enc.shape == (60, 32)
    assert np.all(np.isfinite(enc))
    again = PRMGraph(graph.coords.copy(), k=10).positional_encoding
    np.testing.assert_array_equal(enc, again)


def test_positional_encoding_sign_convention(graph):
    enc = graph.positional_encoding
    for c in range(enc.shape[1]):
        col = enc[:, c]
        if np.abs(col).max() > 0:
            assert col[np.argmax(np.abs(col))] > 0


def test_positional_encoding_columns_are_eigenvectors(graph):
    L = laplacian(graph)
    eigenvalues = np.linalg.eigvals(L)
    eigenvalues = eigenvalues[np.lexsort((eigenvalues.imag, eigenvalues.real))]
    # The dropped first eigenvalue is the smallest: A / (k-1) is row-stochastic, so the
    # constant vector has eigenvalue 1 - sqrt(k - 1), the smallest real part.
    assert eigenvalues[0].real == pytest.approx(1 - np.sqrt(9), abs=1e-9)
    enc = graph.positional_encoding
    checked = 0
    for c in range(32):
        lam = eigenvalues[c + 1]
        gap = np.min(np.abs(np.delete(eigenvalues, c + 1) - lam))
        if abs(lam.imag) > 1e-9 or gap < 1e-6:
            continue  # complex pair: the real part is not an eigenvector; degenerate: ambiguous
        v = enc[:, c]
        assert np.linalg.norm(v) > 0.5
        # The encoding is rounded to float16 precision (relative 2**-11), so the
        # eigen-equation holds to that precision.
        np.testing.assert_allclose(L @ v, lam.real * v, rtol=0, atol=5e-3)
        checked += 1
    assert checked >= 3


def test_positional_encoding_small_graph_is_zero_padded():
    g = PRMGraph(random_coords(12, seed=2), k=4)
    enc = g.positional_encoding
    assert enc.shape == (12, 32)
    np.testing.assert_array_equal(enc[:, 11:], 0.0)
    assert np.all(np.abs(enc[:, :11]).max(axis=0) > 0)


def test_positional_encoding_is_exactly_representable_in_float16(graph):
    enc = graph.positional_encoding
    np.testing.assert_array_equal(enc.astype(np.float16).astype(np.float64), enc)


def test_lazy_rows_equal_all_pairs_and_destination_column(graph):
    lazy = PRMGraph(graph.coords.copy(), k=graph.k, all_pairs=False)
    for node in (0, 1, 5, graph.num_nodes - 1):
        np.testing.assert_array_equal(lazy.shortest_row(node), graph.shortest[node])
    np.testing.assert_array_equal(lazy.to_destination, graph.to_destination)
    # reversed-graph column equals the all-pairs column up to summation order
    np.testing.assert_allclose(graph.to_destination, graph.shortest[:, 0], rtol=1e-12, atol=0)
    np.testing.assert_array_equal(lazy.shortest, graph.shortest)  # computed on first use


def reference_encoding(g):
    """The definition, computed the plain way: a full dense eigen-decomposition, real parts of
    eigenvectors 1..32 as LAPACK returns them, the sign convention, float16 rounding."""
    eigenvalues, eigenvectors = np.linalg.eig(laplacian(g))
    order = np.lexsort((eigenvalues.imag, eigenvalues.real))
    kept = np.real(eigenvectors[:, order[1:33]])
    signs = np.sign(kept[np.argmax(np.abs(kept), axis=0), np.arange(kept.shape[1])])
    encoding = np.zeros((g.num_nodes, 32))
    encoding[:, : kept.shape[1]] = kept * signs
    return encoding.astype(np.float16).astype(np.float64)


@pytest.mark.parametrize("n, k, seed", [(100, 10, 0), (150, 20, 1), (250, 20, 2), (402, 20, 3), (402, 20, 4)])
def test_sparse_positional_encoding_equals_the_dense_definition(n, k, seed):
    g = PRMGraph(random_coords(n, seed=seed), k=k, all_pairs=False)
    assert n >= SPARSE_EIGEN_MIN_NODES  # the ARPACK path is the one under test
    np.testing.assert_array_equal(g.positional_encoding, reference_encoding(g))


def test_positional_encoding_falls_back_to_the_dense_solver_when_arpack_fails(monkeypatch):
    coords = random_coords(150, seed=5)
    expected = PRMGraph(coords, k=20, all_pairs=False).positional_encoding

    calls = []

    def failing_eigs(*args, **kwargs):
        calls.append(1)
        raise ArpackNoConvergence("no convergence", np.empty(0), np.empty((0, 0)))

    monkeypatch.setattr(graph_module, "eigs", failing_eigs)
    np.testing.assert_array_equal(PRMGraph(coords, k=20, all_pairs=False).positional_encoding, expected)
    assert calls  # the sparse solver was tried and failed


def test_positional_encoding_is_independent_of_arpack_call_history():
    coords = random_coords(200, seed=6)
    first = PRMGraph(coords, k=20, all_pairs=False).positional_encoding
    for seed in range(3):  # other decompositions in between advance ARPACK's internal RNG
        PRMGraph(random_coords(200, seed=10 + seed), k=20, all_pairs=False).positional_encoding
    np.testing.assert_array_equal(PRMGraph(coords, k=20, all_pairs=False).positional_encoding, first)
