"""Shared test helpers: slow, straightforward reference implementations (written
independently of the package) that the tests compare against; the suite-wide fixtures; and
the one list of numerics-sensitive tests (:data:`NUMERICS_TESTS`)."""

from __future__ import annotations

import math
import os
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

# ---------------------------------------------------------------- the "numerics" marker
# Tests whose float results depend on the CPU kernels PyTorch picks (ATEN_CPU_CAPABILITY:
# default, avx2, avx512) or on BLAS rounding: the networks, OffRIPP and BC losses, the GP,
# PPO resume and worker-process equality, dataset and state-cache rebuilds. scripts/test.sh
# runs them again under ATEN_CPU_CAPABILITY=default and avx2 (``pytest -m numerics``), so
# that a developer on an AVX-512 machine sees what an AVX2 or older machine computes. Listed
# here, in one place, by file: None marks the whole file, a tuple the tests whose names start
# with one of its prefixes.
NUMERICS_TESTS: dict[str, tuple[str, ...] | None] = {
    "test_nets.py": None,
    "test_gp.py": None,
    "test_offripp.py": ("test_losses_", "test_td_", "test_target_network_"),
    "test_offline_baselines.py": ("test_batch_as_rollout_by_hand", "test_bc_loss_matches"),
    "test_ppo.py": ("test_exact_resume", "test_rollout_matches_replayed", "test_rollouts_split_among_worker",
                    "test_training_with_rollout_workers"),
    "test_dataset.py": ("test_rebuild_", "test_iter_episode_batches"),
    "test_cache.py": ("test_cached_",),
    "test_fruit3d_data.py": ("test_collect_validate_and_replay", "test_state_cache_rebuilds", "test_replay_tolerance"),
    "test_fruit3d_learning.py": ("test_fused_and_plain", "test_light_expert_outputs", "test_fruit3d_training_resumes"),
    "test_deploy_onnx.py": ("test_exported_", "test_onnx_planner_in_online"),
    "test_deploy_online.py": ("test_online_planner_reproduces", "test_parity_"),
}


def pytest_collection_modifyitems(config, items):
    """Attach the ``numerics`` marker to the tests :data:`NUMERICS_TESTS` lists."""
    for item in items:
        prefixes = NUMERICS_TESTS.get(item.path.name, ())
        if prefixes is None or (prefixes and item.name.startswith(prefixes)):
            item.add_marker(pytest.mark.numerics)



# ---------------------------------------------------------------- field
def ref_grid(size: int = 30) -> np.ndarray:
    """x-major evaluation grid written out with explicit loops."""
    pts = []
    for i in range(size):
        for j in range(size):
            pts.append((i / (size - 1), j / (size - 1)))
    return np.array(pts)


def ref_field_unnormalised(means, sigmas, points) -> np.ndarray:
    """CAtNIPP field with its quirk: squared offset divided by sigma (not sigma**2)."""
    out = []
    for x, y in np.asarray(points, dtype=float):
        total = 0.0
        for (mx, my), (sx, sy) in zip(means, sigmas):
            total += 1.0 / (2 * math.pi * sx * sy) * math.exp(-0.5 * ((x - mx) ** 2 / sx + (y - my) ** 2 / sy))
        out.append(total)
    return np.array(out)


# ---------------------------------------------------------------- GP
def ref_matern15(a, b, length_scale=0.45) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    out = np.empty((len(a), len(b)))
    for i in range(len(a)):
        r = np.sqrt(((b - a[i]) ** 2).sum(axis=1)) / length_scale
        out[i] = (1.0 + math.sqrt(3.0) * r) * np.exp(-math.sqrt(3.0) * r)
    return out


def ref_gp(X, y, targets, length_scale=0.45, alpha=1e-10):
    """Textbook GP posterior: K + alpha I, full Cholesky, latent mean and variance."""
    X = np.asarray(X, dtype=float).reshape(-1, 2)
    y = np.asarray(y, dtype=float)
    if len(X) == 0:
        return np.zeros(len(targets)), np.ones(len(targets))
    K = ref_matern15(X, X, length_scale) + alpha * np.eye(len(X))
    Ks = ref_matern15(X, targets, length_scale)
    L = np.linalg.cholesky(K)
    weights = np.linalg.solve(L.T, np.linalg.solve(L, y))
    v = np.linalg.solve(L, Ks)
    mean = Ks.T @ weights
    var = 1.0 - (v * v).sum(axis=0)
    return mean, np.maximum(var, 0.0)


# ---------------------------------------------------------------- graph
def brute_knn(coords, k):
    """(n, k) neighbour table by sorting all distances (self first, distance 0)."""
    coords = np.asarray(coords, dtype=float)
    d = np.sqrt(((coords[:, None, :] - coords[None, :, :]) ** 2).sum(axis=2))
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    return order, np.take_along_axis(d, order, axis=1)


def floyd_warshall(coords, neighbors, unreachable=1000.0):
    """All-pairs shortest paths on the directed graph i -> neighbors[i, 1:]."""
    coords = np.asarray(coords, dtype=float)
    n = len(coords)
    dist = np.full((n, n), np.inf)
    np.fill_diagonal(dist, 0.0)
    for i in range(n):
        for j in neighbors[i][1:]:
            dist[i, j] = min(dist[i, j], float(np.hypot(*(coords[j] - coords[i]))))
    for m in range(n):
        dist = np.minimum(dist, dist[:, m : m + 1] + dist[m : m + 1, :])
    dist[np.isinf(dist)] = unreachable
    return dist


# ---------------------------------------------------------------- measurements
def ref_measurements(route_coords, spacing=0.2):
    """Points at path length spacing, 2*spacing, ... strictly before the route's end."""
    route_coords = np.asarray(route_coords, dtype=float)
    seg = np.hypot(*(route_coords[1:] - route_coords[:-1]).T) if len(route_coords) > 1 else np.empty(0)
    total = float(seg.sum())
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    pts = []
    m = 1
    while spacing * m < total - 1e-12:
        s = spacing * m
        e = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        frac = (s - cum[e]) / seg[e]
        pts.append(route_coords[e] + frac * (route_coords[e + 1] - route_coords[e]))
        m += 1
    return np.array(pts).reshape(-1, 2)


@pytest.fixture
def ref():
    """Namespace of the reference implementations above."""
    return SimpleNamespace(
        grid=ref_grid, field=ref_field_unnormalised, matern=ref_matern15, gp=ref_gp,
        knn=brute_knn, floyd_warshall=floyd_warshall, measurements=ref_measurements,
    )


# ---------------------------------------------------------------- a tiny dataset
@pytest.fixture(scope="session")
def tiny_greedy_dataset(tmp_path_factory):
    """8 greedy episodes on 32-node graphs (budgets 2-2.5), collected once for the whole
    suite; tests only read it (copy it before damaging it)."""
    from offripp.config import CollectConfig, LightConfig
    from offripp.collect import collect

    directory = tmp_path_factory.mktemp("tiny-greedy")
    collect(CollectConfig(behaviour="greedy", episodes=8, episodes_per_shard=4,
                          env=LightConfig(num_nodes=30, budget_range=(2.0, 2.5)), workers=1), directory, progress=False)
    return directory


# ---------------------------------------------------------------- torch threads
@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """One intra-op torch thread for the whole suite: the tensors are tiny, and on a busy
    2-core machine multi-threaded torch is up to 100x slower. Restored at the end."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# ---------------------------------------------------------------- subprocesses
@pytest.fixture
def run_clean():
    """``run_clean(args, cwd, timeout)`` runs a command (a CLI or torchrun launch) outside any
    torchrun of our own (its rank variables removed) with one OpenMP thread, and fails the
    test with its output unless it exits 0."""

    def run(args: list[str], cwd: Path, timeout: float = 120) -> None:
        env = {key: value for key, value in os.environ.items()
               if key not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
        env["OMP_NUM_THREADS"] = "1"
        done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
        assert done.returncode == 0, f"{' '.join(args)} failed:\n{done.stdout}\n{done.stderr}"

    return run
