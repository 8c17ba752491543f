"""Probabilistic roadmap (PRM) graph of the light-intensity task.

Conventions (CAtNIPP reference): node 0 is the destination, node 1 the start, the rest are
uniform samples. Every node is linked to its k nearest neighbours *including itself* in slot
0, so slot 0 is a self-loop and k - 1 slots are real moves. Edges are directed and not
symmetrised (j in i's list does not imply i in j's). All-pairs shortest paths run on that
directed graph; an unreachable pair gets the distance ``UNREACHABLE`` = 1000.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, eigs
from scipy.spatial import cKDTree

from offripp.parallel import blas_controller

UNREACHABLE = 1000.0
POS_ENCODING_DIM = 32


class PRMGraph:
    """A k-nearest-neighbour roadmap over fixed node coordinates.

    Args:
        coords: (n, 2) node coordinates, destination at index 0 and start at index 1.
        k: neighbour slots per node, the node itself included (slot 0).
        all_pairs: compute all-pairs shortest paths now (fast steps; what the environment
            and planners use); False computes rows on demand (cheap replays of datasets).

    Attributes:
        neighbors: (n, k) int64 neighbour table, rows sorted by distance, ``neighbors[i, 0] == i``.
        edge_lengths: (n, k) Euclidean lengths matching ``neighbors``.
        shortest: (n, n) shortest-path distances on the directed graph (1000 if unreachable).
        predecessors: (n, n) predecessor of j on the shortest path from i (-9999 if none).
    """

    def __init__(self, coords: np.ndarray, k: int = 20, all_pairs: bool = True) -> None:
        coords = np.asarray(coords, dtype=np.float64)
        if coords.ndim != 2 or coords.shape[1] != 2:
            raise ValueError(f"node coordinates must have shape (n, 2), got {coords.shape}")
        n = len(coords)
        if n < 2:
            raise ValueError("a graph needs at least a destination (node 0) and a start (node 1)")
        if not isinstance(k, (int, np.integer)) or k < 2:
            raise ValueError(f"k must be an integer >= 2 (the node itself plus a neighbour), got {k!r}")
        if k > n:
            raise ValueError(f"k = {k} neighbour slots need at least {k} nodes, the graph has {n}")
        if not np.all(np.isfinite(coords)):
            raise ValueError("node coordinates must be finite")
        if len(np.unique(coords, axis=0)) != n:
            raise ValueError("node coordinates contain duplicates; every node must be distinct")
        self.coords = coords
        self.k = int(k)
        self.num_nodes = n

        lengths, neighbors = cKDTree(coords).query(coords, k=self.k)
        neighbors = neighbors.astype(np.int64)
        # Distinct coordinates make self the unique distance-0 hit, so slot 0 is the node.
        assert np.array_equal(neighbors[:, 0], np.arange(n))
        self.neighbors = neighbors
        self.edge_lengths = lengths

        rows = np.repeat(np.arange(n), self.k - 1)
        self._adjacency = csr_matrix(
            (lengths[:, 1:].ravel(), (rows, neighbors[:, 1:].ravel())), shape=(n, n))
        self._shortest: np.ndarray | None = None
        self._predecessors: np.ndarray | None = None
        self._rows: dict[int, np.ndarray] = {}
        for array in (self.coords, self.neighbors, self.edge_lengths):
            array.flags.writeable = False
        if all_pairs:
            self._all_pairs()

    def _all_pairs(self) -> None:
        shortest, predecessors = dijkstra(self._adjacency, directed=True, return_predecessors=True)
        shortest[~np.isfinite(shortest)] = UNREACHABLE
        shortest.flags.writeable = False
        predecessors.flags.writeable = False
        self._shortest, self._predecessors = shortest, predecessors

    @property
    def shortest(self) -> np.ndarray:
        """(n, n) all-pairs shortest directed distances (computed on first use if lazy)."""
        if self._shortest is None:
            self._all_pairs()
        return self._shortest

    @property
    def predecessors(self) -> np.ndarray:
        if self._predecessors is None:
            self._all_pairs()
        return self._predecessors

    @property
    def adjacency(self) -> csr_matrix:
        """(n, n) sparse directed edge lengths: every neighbour slot but the node itself.
        Shared with the graph's own shortest paths: read it, never write to it."""
        return self._adjacency

    @cached_property
    def adjacency_avoiding_destination(self) -> csr_matrix:
        """:attr:`adjacency` without the edges into the destination (node 0): the metric of a
        leg that ends anywhere but there, since arriving at the destination ends the episode
        (RAOr's intermediate legs, the waypoint planner's legs)."""
        n = self.num_nodes
        rows = np.repeat(np.arange(n), self.k - 1)
        cols = self.neighbors[:, 1:].ravel()
        lengths = self.edge_lengths[:, 1:].ravel()
        keep = cols != 0
        return csr_matrix((lengths[keep], (rows[keep], cols[keep])), shape=(n, n))

    def shortest_row(self, source: int) -> np.ndarray:
        """(n,) shortest distances from ``source``: a row of ``shortest`` (bit-identical:
        the same single-source Dijkstra), computed alone when the graph is lazy."""
        if self._shortest is not None:
            return self._shortest[source]
        row = self._rows.get(source)
        if row is None:
            row = dijkstra(self._adjacency, directed=True, indices=source)
            row[~np.isfinite(row)] = UNREACHABLE
            row.flags.writeable = False
            self._rows[source] = row
        return row

    @cached_property
    def to_destination(self) -> np.ndarray:
        """(n,) shortest distance from every node to the destination (node 0), by one
        Dijkstra from node 0 on the reversed graph. Used for the budget feature in both eager
        and lazy graphs, so the two give bit-identical observations (the sums run in another
        order than in ``shortest[:, 0]`` and may differ from it in the last bit)."""
        column = dijkstra(self._adjacency.T.tocsr(), directed=True, indices=0)
        column[~np.isfinite(column)] = UNREACHABLE
        column.flags.writeable = False
        return column

    def slot_of(self, node: int, neighbor: int) -> int:
        """Slot index of ``neighbor`` in ``node``'s row; raises ValueError if not an edge."""
        hits = np.flatnonzero(self.neighbors[node] == neighbor)
        if len(hits) == 0:
            raise ValueError(f"{node} -> {neighbor} is not an edge of the roadmap")
        return int(hits[0])

    def shortest_path(self, source: int, target: int) -> list[int]:
        """Node sequence of the shortest directed path source -> target (both included)."""
        if source == target:
            return [source]
        if self.shortest[source, target] >= UNREACHABLE:
            raise ValueError(f"node {target} is unreachable from node {source}")
        path = [target]
        while path[-1] != source:
            path.append(int(self.predecessors[source, path[-1]]))
        return path[::-1]

    @cached_property
    def positional_encoding(self) -> np.ndarray:
        """(n, 32) graph-Laplacian positional encoding, as the reference defines it.

        L = I - A / sqrt(k - 1) with A the directed 0/1 adjacency without self-loops;
        eigenvalues sorted ascending (real part, then imaginary part), the real parts of
        eigenvectors 1..32 kept (the first dropped). Each eigenvector is normalised as LAPACK's
        general solver does (unit norm, its component of largest modulus made real); then
        (our sign convention, LAPACK's is arbitrary) each column is flipped so that its entry
        of largest magnitude is positive (the first such entry on ties). Graphs with fewer
        than 33 nodes are zero-padded. Values are rounded to float16 precision.

        That makes the encoding a function of the graph alone, whichever solver computes it:
        graphs of ``SPARSE_EIGEN_MIN_NODES`` nodes or more use ARPACK for just the 34
        eigenvalues of largest real part of A (8 ms instead of 56 ms for a full dense
        decomposition at 402 nodes), smaller ones and any ARPACK failure the dense solver.
        ``tests/test_graph.py`` checks both give the same bits on random roadmaps.
        """
        wanted = min(POS_ENCODING_DIM + 1, self.num_nodes)
        # One BLAS thread: for a 400x400 matrix threads only contend (measured 0.15 s pinned
        # vs 1.7-4.5 s with default threading on a loaded 2-core machine).
        with blas_controller().limit(limits=1, user_api="blas"):
            eigenvalues = eigenvectors = None
            if self.num_nodes >= SPARSE_EIGEN_MIN_NODES:
                eigenvalues, eigenvectors = self._sparse_laplacian_eigen(wanted + 1)
            if eigenvalues is None:
                eigenvalues, eigenvectors = np.linalg.eig(self._laplacian_dense())
        order = np.lexsort((eigenvalues.imag, eigenvalues.real))
        return _encoding_from_eigenvectors(eigenvectors[:, order[1:wanted]], self.num_nodes)

    def _adjacency_01(self) -> csr_matrix:
        n = self.num_nodes
        return csr_matrix((np.ones(n * (self.k - 1)), (np.repeat(np.arange(n), self.k - 1),
                                                      self.neighbors[:, 1:].ravel())), shape=(n, n))

    def _laplacian_dense(self) -> np.ndarray:
        return np.eye(self.num_nodes) - self._adjacency_01().toarray() / np.sqrt(self.k - 1)

    def _sparse_laplacian_eigen(self, count: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The ``count`` eigenpairs of L with smallest real part, from ARPACK on A (they are
        A's of largest real part: L's eigenvalues are 1 - mu / sqrt(k - 1)); (None, None)
        if ARPACK fails. A fixed start vector keeps the result independent of call history
        (ARPACK's own random start depends on earlier calls in the process)."""
        start = np.random.default_rng(12345).random(self.num_nodes)
        try:
            mu, vectors = eigs(self._adjacency_01(), k=count, which="LR", tol=0, v0=start)
        except (ArpackNoConvergence, ArpackError):
            return None, None
        return 1.0 - mu / np.sqrt(self.k - 1), vectors


SPARSE_EIGEN_MIN_NODES = 100


def _encoding_from_eigenvectors(vectors: np.ndarray, num_nodes: int) -> np.ndarray:
    """Normalise eigenvectors as LAPACK does, keep their real parts, fix signs, round to
    float16 precision and zero-pad to ``POS_ENCODING_DIM`` columns (see positional_encoding)."""
    vectors = np.asarray(vectors, dtype=np.complex128)
    vectors = vectors / np.linalg.norm(vectors, axis=0)
    columns = np.arange(vectors.shape[1])
    pivot = vectors[np.argmax(np.abs(vectors) ** 2, axis=0), columns]
    kept = (vectors * (np.conj(pivot) / np.abs(pivot))).real
    signs = np.sign(kept[np.argmax(np.abs(kept), axis=0), columns])
    signs[signs == 0] = 1.0
    encoding = np.zeros((num_nodes, POS_ENCODING_DIM))
    encoding[:, : kept.shape[1]] = kept * signs
    # Quantised to float16 precision (relative 5e-4, far below what a network resolves)
    # so that datasets store it exactly in half the space.
    encoding = encoding.astype(np.float16).astype(np.float64)
    encoding.flags.writeable = False
    return encoding
