"""``offripp bench env``: our environment against a refit-every-step reference.

Routes come from :class:`GreedyPlanner` run on our :class:`LightIntensityEnv` over
``episodes`` seeded evaluation instances (start (0, 0), destination (1, 1), fixed budget).
Every recorded node route is then replayed through

* ours: ``LightIntensityEnv.move_to`` (measurements, incremental GP update, high-info area,
  Tr(P)) plus ``budget_feature`` and ``action_mask``;
* the reference (:class:`ReferenceLightEnv`): scikit-learn GP refit on all measurements and
  predicted at every node and grid point after every step, same area, Tr(P) and budget rules.

Only that step work is timed (``time.perf_counter`` around each step; resets, observation
dicts and comparisons are outside). The full Gymnasium ``env.step`` (observation dict and
info included) is timed separately for context. Both are timed with all-pairs shortest paths
built at reset, as the reference builds them with its graph; the env's default instead
computes one Dijkstra row per visited node inside the steps (cheaper per episode below ~250
decisions), timed as "step, lazy rows" for context. Graph build is timed on its own: ours is
``PRMGraph(coords, k)`` (cKDTree kNN + scipy Dijkstra) without the positional encoding,
which is timed separately; the reference is the numpy-argsort kNN + pure-Python Dijkstra
from every node. Build times are per graph (mean over episodes). Everything is warmed up
once (the first route replayed, the first graph built) before timing; each timed item is
then run ``repeats`` times and its fastest run kept, with BLAS capped at one thread by
default (see :func:`run_env_bench`).

Agreement: Tr(P) at every state of every route (the initial 900 included), shortest-path
matrices, neighbour tables, node mean/std, budget features and action masks.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import numpy as np

from offripp.bench.reference_env import ReferenceGraph, ReferenceLightEnv
from offripp.envs.light.env import LightIntensityEnv
from offripp.envs.light.graph import PRMGraph
from offripp.envs.light.instance import Instance, evaluation_seed
from offripp.planners.greedy import GreedyPlanner

K = 20
START = (0.0, 0.0)
DESTINATION = (1.0, 1.0)
TARGETS = {"step_speedup": 20.0, "build_speedup": 50.0, "max_rel_diff_cov_trace": 1e-6}


def _rel_diff(ours: np.ndarray, ref: np.ndarray) -> float:
    """Max |ours - ref| / |ref| (0 where both are exactly equal, including both 0)."""
    ours = np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    diff = np.abs(ours - ref)
    scale = np.abs(ref)
    rel = np.divide(diff, scale, out=np.where(diff > 0, np.inf, 0.0), where=scale > 0)
    return float(rel.max()) if rel.size else 0.0


def _greedy_route(instance: Instance) -> list[int]:
    env = LightIntensityEnv.from_instance(instance, k=K, include_pos_encoding=False,
                                          invalid_action="raise")
    planner = GreedyPlanner()
    obs, _ = env.reset()
    planner.reset(obs, env)
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(planner.act(obs))
        done = terminated or truncated
    return list(env.route)


def _replay_ours(instance: Instance, route: list[int], all_pairs: bool = True) -> tuple[float, dict[str, list]]:
    """Seconds of step work and the per-state records (index 0 = after reset).

    ``all_pairs`` (default here): shortest paths for all pairs at reset, as the reference
    computes them at graph build, so build and step compare like with like. The env's
    default (False) computes a Dijkstra row per visited node inside the steps instead."""
    env = LightIntensityEnv.from_instance(instance, k=K, include_pos_encoding=False,
                                          all_pairs_shortest_paths=all_pairs)
    env.reset()
    record = {"trace": [env.cov_trace], "mean": [env.node_mean.copy()],
              "std": [env.node_std.copy()], "feature": [env.budget_feature()],
              "mask": [env.action_mask()]}
    elapsed = 0.0
    for node in route[1:]:
        t0 = time.perf_counter()
        env.move_to(node)
        feature = env.budget_feature()
        mask = env.action_mask(feature)
        elapsed += time.perf_counter() - t0
        record["trace"].append(env.cov_trace)
        record["mean"].append(env.node_mean.copy())  # views of the GP state: copy
        record["std"].append(env.node_std.copy())
        record["feature"].append(feature)
        record["mask"].append(mask)
    return elapsed, record


def _replay_ours_gym(instance: Instance, route: list[int]) -> float:
    """Seconds of full ``env.step`` calls (observation dict and info included)."""
    env = LightIntensityEnv.from_instance(instance, k=K, include_pos_encoding=False,
                                          invalid_action="raise", all_pairs_shortest_paths=True)
    env.reset()
    slots = []
    for a, b in zip(route[:-1], route[1:]):
        slots.append(env.graph.slot_of(a, b))
    elapsed = 0.0
    for slot in slots:
        t0 = time.perf_counter()
        env.step(slot)
        elapsed += time.perf_counter() - t0
    return elapsed


def _replay_ref(instance: Instance, route: list[int], graph: ReferenceGraph) -> tuple[float, dict[str, list]]:
    env = ReferenceLightEnv(k=K)
    env.reset(instance, graph)
    record = {"trace": [env.cov_trace], "mean": [env.node_mean], "std": [env.node_std],
              "feature": [env.budget_feature], "mask": [env.action_mask]}
    elapsed = 0.0
    for node in route[1:]:
        t0 = time.perf_counter()
        env.step_to(node)
        elapsed += time.perf_counter() - t0
        record["trace"].append(env.cov_trace)
        record["mean"].append(env.node_mean)
        record["std"].append(env.node_std)
        record["feature"].append(env.budget_feature)
        record["mask"].append(env.action_mask)
    return elapsed, record


def _timed(fn, *args):
    """(seconds, value) of one call."""
    t0 = time.perf_counter()
    value = fn(*args)
    return time.perf_counter() - t0, value


def _time_pos_encoding(coords: np.ndarray) -> float:
    graph = PRMGraph(coords, K)  # a fresh graph: the encoding is a cached property
    t0 = time.perf_counter()
    graph.positional_encoding
    return time.perf_counter() - t0


def run_env_bench(episodes: int = 3, budget: float = 8.0, num_nodes: int = 400,
                  seed: int = 0, repeats: int = 5, blas_threads: int | None = 1) -> dict[str, Any]:
    """Replay greedy routes through ours and the reference; timings and agreement.

    ``num_nodes`` counts the random PRM points (graphs have num_nodes + 2 nodes); instance i
    uses seed ``seed + 1 + 100 (i + 1)``. Every timed item (one graph build, one route
    replay) is run ``repeats`` times and its fastest run kept, which damps noise from other
    work on the machine. ``blas_threads`` caps the BLAS thread pools for the whole run
    (default 1: both implementations do small linear algebra, and numpy and scipy each
    bring their own OpenBLAS pool, which on a small machine can oversubscribe the cores and
    make timings erratic); None leaves them as they are. Times are seconds unless the key
    says ms.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    with _blas_limit(blas_threads):
        result = _run(episodes, budget, num_nodes, seed, repeats)
    result["blas_threads"] = blas_threads
    return result


def _blas_limit(threads: int | None):
    if threads is None:
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(limits=int(threads), user_api="blas")


def _run(episodes: int, budget: float, num_nodes: int, seed: int, repeats: int) -> dict[str, Any]:
    instances = [Instance.sample(evaluation_seed(seed, i), num_nodes, budget=budget,
                                 start=START, destination=DESTINATION) for i in range(episodes)]
    routes = [_greedy_route(instance) for instance in instances]

    # ---------------------------------------------------------------- graph build
    coords0 = instances[0].node_coords
    PRMGraph(coords0, K)  # warm-up (ours)
    ReferenceGraph(coords0[: min(len(coords0), 2 * K)], K)  # warm-up (reference code paths)
    n_inst = len(instances)
    ours_build = [math.inf] * n_inst
    ref_build = [math.inf] * n_inst
    pos_encoding = [math.inf] * n_inst
    graphs: list[PRMGraph | None] = [None] * n_inst
    ref_graphs: list[ReferenceGraph | None] = [None] * n_inst
    # Repeats are the outer loop, so a burst of load on the machine spoils one repeat of
    # everything rather than every repeat of one item; each item keeps its fastest run.
    for _ in range(repeats):
        for i, instance in enumerate(instances):
            seconds, graphs[i] = _timed(PRMGraph, instance.node_coords, K)
            ours_build[i] = min(ours_build[i], seconds)
            seconds = _time_pos_encoding(instance.node_coords)
            pos_encoding[i] = min(pos_encoding[i], seconds)
            seconds, ref_graphs[i] = _timed(ReferenceGraph, instance.node_coords, K)
            ref_build[i] = min(ref_build[i], seconds)
    # The reference-system-style O(V^2) scan Dijkstra takes seconds per graph: one timing
    # per instance is precise enough, and repeating it would dominate the benchmark.
    scan_build = []
    for i, instance in enumerate(instances):
        seconds, scan_graph = _timed(ReferenceGraph, instance.node_coords, K, "scan")
        scan_build.append(seconds)
        assert np.array_equal(scan_graph.shortest, ref_graphs[i].shortest)
    max_rel_shortest = max(_rel_diff(g.shortest, r.shortest) for g, r in zip(graphs, ref_graphs))
    neighbors_equal = all(np.array_equal(g.neighbors, r.neighbors) for g, r in zip(graphs, ref_graphs))

    # ---------------------------------------------------------------- steps
    _replay_ours(instances[0], routes[0])  # warm-up
    _replay_ours_gym(instances[0], routes[0])
    _replay_ref(instances[0], routes[0], ref_graphs[0])
    ours_times = [math.inf] * n_inst
    ref_times = [math.inf] * n_inst
    gym_times = [math.inf] * n_inst
    lazy_times = [math.inf] * n_inst
    records: list[tuple[dict, dict] | None] = [None] * n_inst
    for _ in range(repeats):
        for i, (instance, route) in enumerate(zip(instances, routes)):
            seconds, ours = _replay_ours(instance, route)
            ours_times[i] = min(ours_times[i], seconds)
            seconds, ref = _replay_ref(instance, route, ref_graphs[i])
            ref_times[i] = min(ref_times[i], seconds)
            gym_times[i] = min(gym_times[i], _replay_ours_gym(instance, route))
            lazy_times[i] = min(lazy_times[i], _replay_ours(instance, route, all_pairs=False)[0])
            records[i] = (ours, ref)
    ours_step, ref_step, ours_gym = sum(ours_times), sum(ref_times), sum(gym_times)
    steps = sum(len(route) - 1 for route in routes)
    max_rel_trace = max_abs_mean = max_abs_std = max_abs_feature = 0.0
    masks_equal = True
    for ours, ref in records:
        max_rel_trace = max(max_rel_trace, _rel_diff(ours["trace"], ref["trace"]))
        max_abs_mean = max(max_abs_mean, float(np.abs(np.subtract(ours["mean"], ref["mean"])).max()))
        max_abs_std = max(max_abs_std, float(np.abs(np.subtract(ours["std"], ref["std"])).max()))
        max_abs_feature = max(max_abs_feature,
                              float(np.abs(np.subtract(ours["feature"], ref["feature"])).max()))
        masks_equal &= bool(np.array_equal(ours["mask"], ref["mask"]))

    ours_build_s = float(np.mean(ours_build))
    ref_build_s = float(np.mean(ref_build))
    ours_ms = 1e3 * ours_step / max(steps, 1)
    ref_ms = 1e3 * ref_step / max(steps, 1)
    result = {
        "episodes": int(episodes),
        "budget": float(budget),
        "num_nodes": int(num_nodes),
        "graph_nodes": int(num_nodes) + 2,
        "k": K,
        "seed": int(seed),
        "repeats": int(repeats),
        "steps": int(steps),
        "ours_ms_per_step": ours_ms,
        "ref_ms_per_step": ref_ms,
        "ours_steps_per_s": steps / ours_step if ours_step > 0 else math.inf,
        "ref_steps_per_s": steps / ref_step if ref_step > 0 else math.inf,
        "step_speedup": ref_step / ours_step if ours_step > 0 else math.inf,
        "ours_gym_ms_per_step": 1e3 * ours_gym / max(steps, 1),
        "ours_lazy_ms_per_step": 1e3 * sum(lazy_times) / max(steps, 1),
        "ours_build_s": ours_build_s,
        # build_speedup is against the reference-system-style scan Dijkstra (the target's
        # baseline); build_speedup_heap against a lean heapq Dijkstra, reported beside it.
        "ref_build_s": float(np.mean(scan_build)),
        "build_speedup": float(np.mean(scan_build)) / ours_build_s if ours_build_s > 0 else math.inf,
        "ref_heap_build_s": ref_build_s,
        "build_speedup_heap": ref_build_s / ours_build_s if ours_build_s > 0 else math.inf,
        "pos_encoding_s": float(np.mean(pos_encoding)),
        "max_rel_diff_cov_trace": max_rel_trace,
        "max_rel_diff_shortest": max_rel_shortest,
        "neighbors_equal": neighbors_equal,
        "max_abs_diff_node_mean": max_abs_mean,
        "max_abs_diff_node_std": max_abs_std,
        "max_abs_diff_budget_feature": max_abs_feature,
        "masks_equal": masks_equal,
        "targets": dict(TARGETS),
    }
    result["meets_targets"] = {
        "step_speedup": result["step_speedup"] >= TARGETS["step_speedup"],
        "build_speedup": result["build_speedup"] >= TARGETS["build_speedup"],
        "max_rel_diff_cov_trace": max_rel_trace <= TARGETS["max_rel_diff_cov_trace"],
    }
    return result


def format_env_bench(result: dict[str, Any]) -> str:
    """Side-by-side table of a :func:`run_env_bench` result."""
    targets = result.get("targets", {})
    met = result.get("meets_targets", {})

    def target(key: str, text: str) -> str:
        if key not in targets:
            return ""
        return f"{text} {'ok' if met.get(key) else 'MISSED'}"

    rows = [
        ("step (ms/step)", f"{result['ours_ms_per_step']:.4f}", f"{result['ref_ms_per_step']:.4f}",
         f"{result['step_speedup']:.1f}x",
         target("step_speedup", f">= {targets.get('step_speedup', 0):g}x")),
        ("steps/s", f"{result['ours_steps_per_s']:.0f}", f"{result['ref_steps_per_s']:.0f}", "", ""),
    ]
    if "ours_gym_ms_per_step" in result:
        rows.append(("gym env.step (ms/step)", f"{result['ours_gym_ms_per_step']:.4f}", "-", "", ""))
    if "ours_lazy_ms_per_step" in result:
        rows.append(("step, lazy rows (env default)", f"{result['ours_lazy_ms_per_step']:.4f}", "-", "",
                     "(Dijkstra row per new node; no all-pairs build)"))
    rows += [
        ("graph build, scan Dijkstra (s)", f"{result['ours_build_s']:.4f}", f"{result['ref_build_s']:.4f}",
         f"{result['build_speedup']:.1f}x",
         target("build_speedup", f">= {targets.get('build_speedup', 0):g}x")),
        ("  vs heapq Dijkstra (s)", f"{result['ours_build_s']:.4f}", f"{result['ref_heap_build_s']:.4f}",
         f"{result['build_speedup_heap']:.1f}x", "(lean Python reference, no target)"),
        ("positional encoding (s)", f"{result['pos_encoding_s']:.4f}", "-", "", ""),
        ("max rel diff Tr(P)", f"{result['max_rel_diff_cov_trace']:.2e}", "", "",
         target("max_rel_diff_cov_trace", f"<= {targets.get('max_rel_diff_cov_trace', 0):g}")),
        ("max rel diff shortest", f"{result['max_rel_diff_shortest']:.2e}", "", "", ""),
    ]
    for key, label in (("max_abs_diff_node_mean", "max abs diff node mean"),
                       ("max_abs_diff_node_std", "max abs diff node std"),
                       ("max_abs_diff_budget_feature", "max abs diff budget feat")):
        if key in result:
            rows.append((label, f"{result[key]:.2e}", "", "", ""))
    for key, label in (("neighbors_equal", "neighbour tables equal"), ("masks_equal", "action masks equal")):
        if key in result:
            rows.append((label, str(result[key]), "", "", ""))
    head = ("", "ours", "reference", "speedup", "target")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]

    def line(row: tuple[str, ...]) -> str:
        cells = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:4], widths[1:4])]
        return "  ".join(cells + [row[4]]).rstrip()

    title = (f"env bench: {result['episodes']} episode(s), budget {result['budget']:g}, "
             f"{result['num_nodes'] + 2} nodes (k={result.get('k', K)}), {result['steps']} steps"
             + (f", best of {result['repeats']}" if "repeats" in result else "")
             + (f", {result['blas_threads']} BLAS thread(s)" if result.get("blas_threads") else ""))
    rule = "-" * max(len(line(r)) for r in rows + [head])
    return "\n".join([title, line(head), rule] + [line(r) for r in rows])
