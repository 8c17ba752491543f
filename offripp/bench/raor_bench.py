"""``offripp bench raor``: RAOr's decisions per second with each engine, side by side in one
run, and its route scoring against the same core's matmul rate.

Every engine (:data:`offripp.planners.raor.ENGINES` but "auto") plans the same evaluation
instances (``Instance.sample(evaluation_seed(seed, i), nodes, budget)``, start (0, 0),
destination (1, 1)) with the same planner seed. The engines take turns per instance, so a
load that changes during the run affects all of them alike. Before timing, each engine plans
one decision of a throwaway episode (numba loads its compiled fill from its cache, or compiles
it). The planner's own ``act`` wall time is the measured time. The engines must give the same
routes; the bench says whether they did.

Scoring rate: on a state half-way along the first instance's route, every route that one
decision scored is scored again (``repeats`` times, the fastest kept) by the planner's fantasised
Tr(P) scorer. Its floating-point operations are counted from the shapes, dense linear algebra only:
with p measurement points on a route, m readings so far and T high-information targets,
the triangular solve (m^2 p), the two products with the whitened kernel (2 p^2 m + 2 p m T), the
Cholesky factor (p^3 / 3), its solve (2 p^2 T) and the final weighted sum (2 p T). The Matern
kernels' element-wise work is not counted. The rate is set against one core's float64 matmul
rate (RAOr runs in float64 on one BLAS thread).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from offripp.bench.timing import cpu_flags, cpu_name, matmul_gflops
from offripp.envs.light.env import LightIntensityEnv
from offripp.envs.light.instance import Instance, evaluation_seed
from offripp.parallel import blas_controller
from offripp.planners import raor_fill
from offripp.planners.raor import RAOrPlanner, polyline_measurements

START = (0.0, 0.0)
DESTINATION = (1.0, 1.0)


def _engines() -> list[str]:
    return ["reference", "numpy"] + (["compiled"] if raor_fill.COMPILED else [])


def _env(seed: int, nodes: int, budget: float) -> LightIntensityEnv:
    instance = Instance.sample(seed, nodes, budget=budget, start=START, destination=DESTINATION)
    return LightIntensityEnv.from_instance(instance, invalid_action="raise")


def _episode(engine: str, seed: int, nodes: int, budget: float, iterations: int,
             stop_after: int | None = None) -> tuple[RAOrPlanner, LightIntensityEnv, list[int]]:
    env = _env(seed, nodes, budget)
    planner = RAOrPlanner(iterations=iterations, seed=seed, engine=engine)
    obs, _ = env.reset()
    planner.reset(obs, env)
    while stop_after is None or planner.stats["decisions"] < stop_after:
        obs, _, terminated, truncated, _ = env.step(planner.act(obs))
        if terminated or truncated:
            break
    return planner, env, list(env.route)


def _scoring_flops(points: int, readings: int, targets: int) -> float:
    p, m, t = points, readings, targets
    return m * m * p + 2 * p * p * m + 2 * p * m * t + p ** 3 / 3 + 2 * p * p * t + 2 * p * t


def _scoring_rate(nodes: int, budget: float, iterations: int, seed: int, repeats: int) -> dict[str, Any]:
    """Route scoring on one mid-route decision: GFLOP/s of its dense linear algebra."""
    _, _, route = _episode("numpy", seed, nodes, budget, iterations)
    planner, env, _ = _episode("numpy", seed, nodes, budget, iterations, stop_after=max(len(route) // 2, 1))
    planner.act(env.observation())  # the decision whose routes are scored again
    scorer = planner._scorer
    point_sets = [polyline_measurements(env.graph.coords[planner._expand(list(r))], env.residual, env.sample_length)
                  for r in planner._cache]
    point_sets = [p for p in point_sets if len(p)]
    targets = len(scorer.target_index)
    flops = sum(_scoring_flops(len(p), scorer.m, targets) for p in point_sets)
    best = np.inf
    for _ in range(repeats):
        started = time.perf_counter()
        for points in point_sets:
            scorer(points)
        best = min(best, time.perf_counter() - started)
    return {"routes": len(point_sets), "readings": int(scorer.m), "targets": targets,
            "mean_points": float(np.mean([len(p) for p in point_sets])) if point_sets else 0.0,
            "scoring_ms_per_route": 1e3 * best / max(len(point_sets), 1), "scoring_gflops": flops / best / 1e9}


def run_raor_bench(episodes: int = 4, budget: float = 8.0, num_nodes: int = 400, iterations: int = 8,
                   seed: int = 0, repeats: int = 5) -> dict[str, Any]:
    """Decisions per second of every engine over the same ``episodes`` instances, whether they
    gave the same routes, and the scoring rate against one core's float64 matmul rate."""
    engines = _engines()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with blas_controller().limit(limits=1, user_api="blas"):
            for engine in engines:  # warm-up (numba's cache load or compile) outside the timing
                _episode(engine, evaluation_seed(seed + 1, 10_000), 60, 2.0, 1, stop_after=1)
            seconds = {e: 0.0 for e in engines}
            decisions = {e: 0 for e in engines}
            routes_scored = {e: 0 for e in engines}
            same = True
            for i in range(episodes):
                instance_seed = evaluation_seed(seed, i)
                first_route = None
                for engine in engines:
                    planner, _, route = _episode(engine, instance_seed, num_nodes, budget, iterations)
                    seconds[engine] += planner.stats["act_time"]
                    decisions[engine] += planner.stats["decisions"]
                    routes_scored[engine] += planner.stats["routes"]
                    first_route = route if first_route is None else first_route
                    same = same and route == first_route
            scoring = _scoring_rate(num_nodes, budget, iterations, evaluation_seed(seed, 0), repeats)
            matmul = matmul_gflops(dtype=torch.float64)
    finally:
        torch.set_num_threads(threads)
    per_engine = {e: {"decisions_per_s": decisions[e] / seconds[e], "seconds_per_episode": seconds[e] / episodes,
                      "routes_per_s": routes_scored[e] / seconds[e]} for e in engines}
    fastest = engines[-1]
    return {
        "cpu": cpu_name(), "cpu_flags": [f for f in cpu_flags() if f in ("avx2", "avx512f")],
        "episodes": episodes, "budget": budget, "nodes": num_nodes, "iterations": iterations, "seed": seed,
        "decisions": decisions[engines[0]], "engines": per_engine, "same_routes": same,
        "speedup": per_engine[fastest]["decisions_per_s"] / per_engine["reference"]["decisions_per_s"],
        "fastest": fastest, **scoring, "matmul_float64_gflops": matmul,
        "scoring_fraction_of_matmul": scoring["scoring_gflops"] / matmul,
    }


def format_raor_bench(result: dict[str, Any]) -> str:
    lines = [f"RAOr, {result['iterations']} iterations, {result['episodes']} instances, {result['nodes']} nodes, "
             f"budget {result['budget']:g}, one core ({result['cpu']}, {' '.join(result['cpu_flags'])})",
             f"{'engine':<10} {'decisions/s':>12} {'s/episode':>10} {'routes/s':>10}"]
    for engine, row in result["engines"].items():
        lines.append(f"{engine:<10} {row['decisions_per_s']:>12.1f} {row['seconds_per_episode']:>10.2f} "
                     f"{row['routes_per_s']:>10.0f}")
    lines.append(f"speed-up {result['fastest']} / reference: {result['speedup']:.2f}x; "
                 f"same routes: {'yes' if result['same_routes'] else 'NO'}")
    lines.append(f"scoring: {result['scoring_ms_per_route']:.3f} ms per route ({result['mean_points']:.1f} points, "
                 f"{result['readings']} readings, {result['targets']} targets): {result['scoring_gflops']:.2f} GFLOP/s "
                 f"of dense linear algebra = {100 * result['scoring_fraction_of_matmul']:.1f}% of the core's float64 "
                 f"matmul ({result['matmul_float64_gflops']:.1f} GFLOP/s)")
    return "\n".join(lines)
