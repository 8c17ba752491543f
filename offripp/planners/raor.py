"""RAOr: randomised anytime orienteering (after Arora & Scherer, ICRA 2017), receding horizon
on the PRM roadmap, scored by the GP's fantasised Tr(P).

Written from the paper's idea (see ``docs/design/catnipp-reference.md`` §8.2),
not from any published code. Every choice below is ours.

Problem per decision
    From the current node ``s`` to the destination ``g`` (node 0) with the remaining budget
    ``B``, choose an ordered set of PRM waypoints ``s -> w_1 -> ... -> w_k -> g`` whose length on
    the shortest-path (SP) metric is at most ``B``, minimising the fantasised Tr(P): the sum of
    GP variances over the *current* high-information grid points after (value-free)
    measurements every ``sample_length`` along the expanded PRM polyline, the residual of the
    robot carried over (the same rule as the environment). Only the first PRM edge of the
    best route is executed; the belief is updated with real measurements and we replan.

Metric
    ``env.graph.shortest`` is the directed all-pairs SP. A shortest path between two
    intermediate waypoints may pass *through* the destination, and arriving there ends the
    episode; so legs that end at an intermediate waypoint use a second all-pairs SP computed
    once per episode on the roadmap with the edges into node 0 removed, and only legs that end
    at node 0 use ``env.graph.shortest``. The metric keeps the triangle inequality, so a
    candidate that does not fit now never fits after more insertions; we drop it for good.

Candidates
    The budget ellipse: nodes ``v`` (not ``s``, not ``g``) with ``SP(s,v) + SP(v,g) <= B``.

One iteration (= one candidate route)
    * Either a *fresh* route ``[s, g]`` or, with probability ``perturb_prob`` once an incumbent
      exists, the incumbent with each waypoint removed with probability ``removal_fraction``
      (a large-neighbourhood perturbation: RAOr's random restarts plus a warm-start bias, the
      anytime heuristic the paper suggests).
    * The route is then filled: candidates are drawn in random order without replacement and
      each is inserted by cheapest insertion on the SP metric if the route still fits in
      ``B``, until the pool is exhausted (a maximal feasible set) or ``max_attempts`` draws
      have been made. The order is biased: a Gumbel-top-k draw proportional to
      ``weight ** bias_power``, where the weight of node ``v`` is the Tr(P) drop that a single
      measurement at ``v`` would give (``bias="info"``, default), the GP std at ``v``
      (``bias="std"``) or constant (``bias="uniform"``, or ``bias_power=0``).
      Implementation: drawing candidates one by one and testing each is equivalent to
      repeatedly taking the first candidate in the order that currently fits (every earlier
      one does not fit and is dropped); we keep each candidate's cheapest insertion cost
      up to date incrementally after each insertion, so a fill costs O(candidates) numpy
      work per inserted waypoint instead of per draw. Candidates whose insertion costs
      nothing (already on the expanded path) are dropped, they would not change the route.
    * Warm start: before the iterations, the previous decision's best route without its first
      edge (its remaining waypoints) is re-scored, and also filled with the new slack.
    * The best-scoring route over all iterations is kept (lower Tr(P) is better; ties keep
      the earlier route, so the warm start wins ties).

Scoring
    Mathematically ``env.gp.fantasized_variance(points, num_nodes + flatnonzero(high_info))``
    summed (``fast_scoring=False`` calls exactly that). The default fast path computes the
    same quantity with everything that does not depend on the route cached once per decision
    (the Cholesky factor and projections of the GP, the high-information targets) and Matern
    kernels through ``scipy.spatial.distance.cdist``; the tests check that both agree.
    Measurement points along the polyline are placed with a vectorised equivalent of
    ``path_measurements`` (same rule; checked in the tests). The whole route is scored by
    default; ``horizon`` (path length) limits scoring to a prefix if one wants it cheaper.
    Identical routes within a decision are scored once.

Execution and safety
    Routes are planned against ``B - 1e-6`` so the executed edge always satisfies the
    environment's strict mask (budget feature > 0). If the chosen slot is masked anyway (ties
    at the budget boundary), we fall back to the unmasked slot that minimises
    ``edge + SP(neighbour, g)``, i.e. the feasible move on a shortest path toward ``g``.

Engines
    ``engine`` picks how the routes are computed, never which: every engine gives the same
    routes, scores and per-slot scores bit for bit for the same seed (the tests check it).
    "reference" is the original form. "numpy" caches, per episode, the Matern kernels of the
    bias weights (node to high-information grid point, reading to node; the same numbers,
    computed once instead of every decision). "compiled" adds the route fill of
    :mod:`offripp.planners.raor_fill` compiled by numba (the same operations in the same
    order). "auto" is "compiled" when numba is installed, else "numpy".

Per-slot scores
    After each decision ``last_slot_scores`` (k,) holds, per neighbour slot of the current
    node, the lowest fantasised Tr(P) of the routes scored in that decision whose first PRM
    move goes to that neighbour (NaN for a masked slot or one no scored route starts with).
    The planned first move's entry is the decision's best score. Recording them costs no random
    draws, so the routes are the same with or without anyone reading them; collections store
    them as ``solver_scores`` (:mod:`offripp.data.format`).

Seeding
    The planner owns a ``np.random.Generator``. ``reset`` reseeds it from
    ``SeedSequence([seed, episode])`` where ``episode`` is ``self.episode_seed`` if set (an int,
    e.g. the evaluation episode index; it is not changed by the planner), otherwise the number
    of previous ``reset`` calls of this planner. So a fresh planner with the same ``seed``
    on the same instance gives the same route; ``time_limit`` makes the result depend on
    the machine's speed and so breaks that.

Planning cost
    Grows linearly with ``iterations`` (routes built and scored per decision); ``time_limit``
    (seconds per decision, optional) stops earlier. ``stats`` accumulates decisions,
    routes scored and wall time of ``act``. BLAS is limited to one thread inside ``act``
    (``blas_threads``): with matrices this small, threads only contend.

Defaults and measured trade-off
    ``iterations=8, bias="info", bias_power=1, perturb_prob=0.8, removal_fraction=0.3``,
    whole-route scoring. On 400-node instances ``Instance.sample(1 + 100 i, 400, budget=B,
    start=(0, 0), destination=(1, 1), field_order="blocked")`` (the instances before the
    reference's draw order was adopted), i = 0..7, one CPU core, mean final Tr(P) / mean
    ``act`` wall time per episode:

    ===========  ==============  ==============  ==============
    iterations   B = 6           B = 8           B = 10
    ===========  ==============  ==============  ==============
    2            13.2 / 0.6 s    7.2 / 1.0 s     4.4 / 1.5 s
    8 (default)  12.3 / 1.1 s    6.0 / 2.1 s     3.9 / 3.6 s
    32           10.7 / 3.3 s    5.7 / 6.8 s     3.8 / 12.5 s
    ===========  ==============  ==============  ==============

    (GreedyPlanner on the same instances: median 25.4 / 15.0 / 13.7, mean 67 / 60 / 58.)
    Bias "uniform" was within noise of "info" at 8 iterations and a little cheaper;
    ``bias_power=2`` was worse; ``perturb_prob`` 0.5 vs 0.8 within noise.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.distance import cdist

from offripp.parallel import blas_controller
from offripp.planners.base import FEASIBILITY_MARGIN
from offripp.planners.raor_fill import COMPILED, fill_compiled, fill_numpy

_SQRT3 = np.sqrt(3.0)
ENGINES = ("auto", "compiled", "numpy", "reference")


def _matern15(a: np.ndarray, b: np.ndarray, length_scale: float) -> np.ndarray:
    scaled = cdist(a, b) * (_SQRT3 / length_scale)
    return (1.0 + scaled) * np.exp(-scaled)


def polyline_measurements(coords: np.ndarray, residual: float, spacing: float) -> np.ndarray:
    """Measurement points along the polyline ``coords`` (P, 2): the rule of
    :func:`offripp.envs.light.measurements.path_measurements` in arc-length form. With
    ``r`` the residual, points lie at arc length ``spacing - r + j * spacing`` strictly before
    the end of the polyline (a point exactly on an inner vertex is kept)."""
    coords = np.asarray(coords, dtype=np.float64)
    if len(coords) < 2:
        return np.empty((0, 2))
    seg = np.hypot(*(coords[1:] - coords[:-1]).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    first = spacing - residual
    if not total > first:
        return np.empty((0, 2))
    count = int(np.ceil((total - first) / spacing))
    arc = first + spacing * np.arange(count + 1)
    arc = arc[arc < total]
    return np.stack([np.interp(arc, cum, coords[:, 0]), np.interp(arc, cum, coords[:, 1])], axis=1)


class _Scorer:
    """Fantasised Tr(P) over fixed targets for the current GP, with per-decision caches."""

    def __init__(self, gp: Any, target_index: np.ndarray, fast: bool = True) -> None:
        self.gp = gp
        self.target_index = target_index
        self.fast = fast and all(hasattr(gp, name) for name in ("_chol", "_proj", "_x"))
        self.base = gp.variance[target_index]
        self.base_sum = float(self.base.sum())
        if not self.fast or len(target_index) == 0:
            return
        m = gp.count
        self.m = m
        self.length_scale = gp.length_scale
        self.alpha = gp.alpha
        self.targets = gp.targets[target_index]
        self.chol = gp._chol[:m, :m]
        self.x = gp._x[:m]
        self.proj = gp._proj[:m][:, target_index]

    def __call__(self, points: np.ndarray) -> float:
        if len(self.target_index) == 0:
            return 0.0
        if len(points) == 0:
            return self.base_sum
        if not self.fast:
            return float(self.gp.fantasized_variance(points, self.target_index).sum())
        ls = self.length_scale
        new_cov = _matern15(points, self.targets, ls)
        schur = _matern15(points, points, ls)
        if self.m:
            lower = solve_triangular(self.chol, _matern15(self.x, points, ls), lower=True,
                                     check_finite=False)
            schur -= lower.T @ lower
            new_cov -= lower.T @ self.proj
        jitter = self.alpha
        eye = np.eye(len(points))
        while True:  # the GP's own jitter policy (fantasized_variance)
            try:
                factor = cho_factor(schur + jitter * eye, lower=True, check_finite=False)
                break
            except np.linalg.LinAlgError:
                jitter *= 10.0
                if jitter > 1e-2:
                    raise
        reduction = (new_cov * cho_solve(factor, new_cov, check_finite=False)).sum(axis=0)
        return float(np.maximum(self.base - reduction, 0.0).sum())

    def single_point_gain(self, nodes_xy: np.ndarray, target_cov: np.ndarray | None = None,
                          point_cov: np.ndarray | None = None) -> np.ndarray:
        """Tr(P) drop from one measurement at each of the (C, 2) points (bias weights).
        ``target_cov`` (C, targets) and ``point_cov`` (measurements, C), if given, are the
        kernels ``_matern15(nodes_xy, targets)`` and ``_matern15(x, nodes_xy)`` taken from a
        per-episode cache (the same numbers, computed once)."""
        if len(self.target_index) == 0:
            return np.ones(len(nodes_xy))
        gp = self.gp
        if not self.fast:
            return np.array([self.base_sum - self(p[None, :]) for p in nodes_xy])
        ls = self.length_scale
        cov = _matern15(nodes_xy, self.targets, ls) if target_cov is None else target_cov
        var = np.ones(len(nodes_xy))
        if self.m:
            if point_cov is None:
                point_cov = _matern15(self.x, nodes_xy, ls)
            lower = solve_triangular(self.chol, point_cov, lower=True, check_finite=False)
            cov -= lower.T @ self.proj
            var -= (lower * lower).sum(axis=0)
        var = np.maximum(var, 0.0) + gp.alpha
        gain = np.minimum(cov * cov / var[:, None], self.base[None, :]).sum(axis=1)
        return np.maximum(gain, 0.0)


class RAOrPlanner:
    """Randomised anytime orienteering, receding horizon; see the module docstring.

    Args:
        iterations: candidate routes built and scored per decision (the warm start is extra).
        seed: base seed of the planner's generator (reseeded per episode, see module doc).
        time_limit: optional wall-clock seconds per decision (at least one route is built).
        bias: candidate-order weights: "info" (single-measurement Tr(P) drop), "std" or "uniform".
        bias_power: exponent on the weights (0 = uniform order).
        perturb_prob: probability that an iteration perturbs the incumbent instead of a
            fresh route.
        removal_fraction: per-waypoint removal probability of a perturbation.
        max_attempts: cap on candidate draws per fill (None: the whole ellipse).
        horizon: score only the first ``horizon`` of path length (None: the whole route).
        fast_scoring: use the cached scorer (False: ``env.gp.fantasized_variance`` itself).
        episode_seed: fixed per-episode seed component (None: count resets).
        blas_threads: BLAS threads during ``act`` via threadpoolctl if installed (None: leave
            as is). The matrices are tiny; extra BLAS threads only add contention.
        score_moves: after the iterations, build one more route per feasible first move (that
            move, then a fresh fill), so that every unmasked slot has a score; the best route
            overall is executed (a stronger, slower planner; see "Per-slot scores").
        common_fill: with score_moves, fill every first move's route in one shared random
            order (common random numbers) instead of a fresh order per move, so that two
            slots' scores differ by their first move rather than by their fills' luck. A
            different random stream: routes differ from score_moves alone.
        move_fills: with score_moves, fills per first move (each slot's score is its best
            route over them; with common_fill, fill f of every move shares one order). More
            fills make the per-slot scores less noisy and cost as many routes again; 1: the
            single fill (the routes before this option existed).
        engine: how the same routes are computed (see "Engines" in the module docstring):
            "auto" (default: "compiled" when numba is installed, else "numpy"), "compiled",
            "numpy" or "reference" (the original form, for benchmarks and tests).
    """

    name = "raor"

    def __init__(self, iterations: int = 8, seed: int = 0, time_limit: float | None = None,
                 bias: str = "info", bias_power: float = 1.0, perturb_prob: float = 0.8,
                 removal_fraction: float = 0.3, max_attempts: int | None = None,
                 horizon: float | None = None, fast_scoring: bool = True,
                 episode_seed: int | None = None, blas_threads: int | None = 1,
                 engine: str = "auto", score_moves: bool = False, common_fill: bool = False,
                 move_fills: int = 1) -> None:
        if int(iterations) < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if bias not in ("info", "std", "uniform"):
            raise ValueError(f"bias must be 'info', 'std' or 'uniform', got {bias!r}")
        if not 0.0 <= perturb_prob <= 1.0 or not 0.0 <= removal_fraction <= 1.0:
            raise ValueError("perturb_prob and removal_fraction must lie in [0, 1]")
        if max_attempts is not None and max_attempts < 1:
            raise ValueError("max_attempts must be >= 1 or None")
        if time_limit is not None and not time_limit > 0:
            raise ValueError("time_limit must be positive or None")
        if horizon is not None and not horizon > 0:
            raise ValueError("horizon must be positive or None")
        for name, flag in (("fast_scoring", fast_scoring), ("score_moves", score_moves), ("common_fill", common_fill)):
            if not isinstance(flag, (bool, np.bool_)):
                raise ValueError(f"{name} must be true or false, got {flag!r}")
        if common_fill and not score_moves:
            raise ValueError("common_fill applies to the per-move routes: it needs score_moves=true")
        if isinstance(move_fills, bool) or int(move_fills) != move_fills or move_fills < 1:
            raise ValueError(f"move_fills must be a whole number >= 1, got {move_fills!r}")
        if move_fills > 1 and not score_moves:
            raise ValueError("move_fills applies to the per-move routes: it needs score_moves=true")
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
        if engine == "compiled" and not COMPILED:
            raise ValueError("engine 'compiled' needs numba (pip install numba); 'numpy' computes the same")
        if engine == "auto":
            engine = "compiled" if COMPILED else "numpy"
        self.engine = engine
        self._fill_route = fill_compiled if engine == "compiled" else fill_numpy
        self.iterations = int(iterations)
        self.seed = int(seed)
        self.time_limit = time_limit
        self.bias = bias
        self.bias_power = float(bias_power)
        self.perturb_prob = float(perturb_prob)
        self.removal_fraction = float(removal_fraction)
        self.max_attempts = max_attempts
        self.horizon = horizon
        self.score_moves = bool(score_moves)
        self.common_fill = bool(common_fill)
        self.move_fills = int(move_fills)
        # With score_moves, the first moves (neighbour nodes) to build a route for at the next
        # decision; None: every feasible one. A guide (offripp.planners.guided) sets it.
        self.move_nodes: set[int] | None = None
        self.fast_scoring = bool(fast_scoring)
        self.episode_seed = episode_seed
        self.blas_threads = blas_threads
        self._resets = 0
        self.env: Any = None
        self.rng = np.random.default_rng(self.seed)
        self.plan: list[int] | None = None
        self.stats = {"decisions": 0, "routes": 0, "act_time": 0.0}
        self.last_slot_scores: np.ndarray | None = None

    # ------------------------------------------------------------------ episode set-up
    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        if env is None:
            raise ValueError("RAOrPlanner needs the environment (the robot's belief) at reset")
        self.env = env
        episode = self.episode_seed if self.episode_seed is not None else self._resets
        self._resets += 1
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(episode)]))
        self.plan = None
        self.stats = {"decisions": 0, "routes": 0, "act_time": 0.0}
        graph = env.graph
        n = graph.num_nodes
        self._coords = np.asarray(graph.coords)
        # SP metric for legs ending at an intermediate waypoint: no path may pass through the
        # destination (arriving there ends the episode). Legs ending at node 0 use graph.shortest.
        metric, pred = dijkstra(graph.adjacency_avoiding_destination, directed=True, return_predecessors=True)
        full = np.asarray(graph.shortest, dtype=np.float64)
        metric[:, 0] = np.where(full[:, 0] >= 1000.0, np.inf, full[:, 0])
        metric[0, :] = np.inf  # never leave the destination
        metric[0, 0] = 0.0
        self._metric = metric
        self._metric_t = np.ascontiguousarray(metric.T)
        self._pred = pred
        self._legs: dict[tuple[int, int], list[int]] = {}
        # Per-episode kernel caches of the bias weights (engines other than "reference"): node to
        # high-information grid point, and measurement point to node, grown as readings arrive.
        gp = env.gp
        self._cache_kernels = (self.engine != "reference" and self.bias == "info" and self.bias_power != 0.0
                               and self.fast_scoring and hasattr(gp, "points"))
        if self._cache_kernels:
            self._node_grid_cov = _matern15(self._coords, gp.targets[env.num_nodes:], gp.length_scale)
            self._point_node_cov = np.empty((0, n))

    # ------------------------------------------------------------------ helpers
    def _leg(self, a: int, b: int) -> list[int]:
        """PRM node path a -> b (both included) on the planner's metric."""
        key = (a, b)
        path = self._legs.get(key)
        if path is None:
            if a == b:
                path = [a]
            elif b == 0:
                path = self.env.graph.shortest_path(a, 0)
            else:
                path = [b]
                while path[-1] != a:
                    path.append(int(self._pred[a, path[-1]]))
                path.reverse()
            self._legs[key] = path
        return path

    def _expand(self, route: list[int]) -> list[int]:
        nodes = [route[0]]
        for a, b in zip(route[:-1], route[1:]):
            nodes.extend(self._leg(a, b)[1:])
        return nodes

    def _length(self, route: list[int]) -> float:
        r = np.asarray(route)
        return float(self._metric[r[:-1], r[1:]].sum())

    def _score(self, route: list[int]) -> float:
        key = tuple(route)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        coords = self._coords[self._expand(route)]
        if self.horizon is not None:
            coords = _truncate_polyline(coords, self.horizon)
        points = polyline_measurements(coords, self.env.residual, self.env.sample_length)
        value = self._scorer(points)
        self._cache[key] = value
        self.stats["routes"] += 1
        # The best route seen through each first move: the per-slot scores a learner can use.
        first = self._leg(route[0], route[1])[1] if len(route) > 1 else route[0]
        if value < self._first_move_best.get(first, np.inf):
            self._first_move_best[first] = value
        return value

    def _fill(self, route: list[int], total: float, budget: float,
              gumbel: np.ndarray | None = None) -> tuple[list[int], float]:
        """Insert candidates in a fresh random (biased) order by cheapest insertion while the
        route fits in ``budget``; see the module docstring for the equivalence used. ``gumbel``
        (one draw per entry of the candidate list) fixes the order's noise instead of a fresh draw."""
        metric, metric_t = self._metric, self._metric_t
        cand = self._candidates
        if len(route) > 2:
            keep = ~np.isin(cand, route)
            cand = cand[keep]
            gumbel = None if gumbel is None else gumbel[keep]
        if len(cand) == 0:
            return route, total
        if gumbel is None:
            gumbel = self.rng.gumbel(size=len(cand))
        keys = gumbel + self._log_weight[cand]
        order = np.argsort(-keys, kind="stable")
        if self.max_attempts is not None:
            order = order[: self.max_attempts]
        cand = cand[order]  # draw order
        return self._fill_route(metric, metric_t, route, cand, total, budget)

    def _score_every_move(self, obs: dict[str, Any], cur: int, budget: float, best_route: list[int],
                          best_score: float) -> tuple[list[int], float]:
        """``move_fills`` more routes per feasible first move: the move, then a fresh fill from
        its end with the budget left (so every unmasked slot gets a score, the best of its
        fills); the best route overall wins."""
        metric = self._metric
        mask = np.asarray(obs["action_mask"]) > 0
        moves = []
        for v in np.unique(np.asarray(obs["neighbors"])[cur][mask]):
            v = int(v)
            if self.move_nodes is not None and v not in self.move_nodes:
                continue
            if v == cur or v == 0:  # staying scores nothing new; the direct route is already scored
                continue
            rest = budget - metric[cur, v]
            if metric[v, 0] <= rest:
                moves.append((v, rest))
        for _ in range(self.move_fills):
            # common random numbers: one draw for every move's fill (see common_fill)
            shared = self.rng.gumbel(size=len(self._candidates)) if self.common_fill else None
            for v, rest in moves:
                tail, _ = self._fill([v, 0], float(metric[v, 0]), rest, shared)
                route = [cur] + tail
                score = self._score(route)
                if score < best_score:
                    best_route, best_score = route, score
        return best_route, best_score

    def _repair(self, route: list[int], budget: float) -> tuple[list[int], float]:
        """Drop waypoints (largest saving first) until the route fits."""
        total = self._length(route)
        metric = self._metric
        while total > budget and len(route) > 2:
            r = np.asarray(route)
            saving = metric[r[:-2], r[1:-1]] + metric[r[1:-1], r[2:]] - metric[r[:-2], r[2:]]
            j = int(np.argmax(saving))
            route.pop(j + 1)
            total -= float(saving[j])
        return route, self._length(route)

    def _fallback_slot(self, obs: dict[str, Any]) -> int:
        mask = np.asarray(obs["action_mask"]) > 0
        if not mask.any():
            raise RuntimeError("no feasible move: every neighbour slot is masked")
        cur = int(obs["current_node"])
        graph = self.env.graph
        progress = np.asarray(graph.edge_lengths)[cur] + np.asarray(graph.shortest)[graph.neighbors[cur], 0]
        return int(np.argmin(np.where(mask, progress, np.inf)))

    # ------------------------------------------------------------------ decision
    def act(self, obs: dict[str, Any]) -> int:
        if self.env is None:
            raise RuntimeError("call reset(obs, env) before act()")
        started = time.perf_counter()
        if self.blas_threads is None:
            slot = self._act(obs, started)
        else:
            with blas_controller().limit(limits=self.blas_threads, user_api="blas"):
                slot = self._act(obs, started)
        self.stats["decisions"] += 1
        self.stats["act_time"] += time.perf_counter() - started
        return slot

    def _act(self, obs: dict[str, Any], started: float) -> int:
        env = self.env
        cur = int(obs["current_node"])
        budget = float(env.remaining_budget) - FEASIBILITY_MARGIN
        metric = self._metric
        n = env.graph.num_nodes

        target_index = env.num_nodes + np.flatnonzero(np.asarray(env.high_info))
        self._scorer = _Scorer(env.gp, target_index, fast=self.fast_scoring)
        self._cache: dict[tuple[int, ...], float] = {}
        self._first_move_best: dict[int, float] = {}

        ellipse = metric[cur] + metric[:, 0] <= budget
        ellipse[[cur, 0]] = False
        self._candidates = np.flatnonzero(ellipse)
        if self.bias_power == 0.0 or self.bias == "uniform" or len(self._candidates) == 0:
            weight = np.ones(n)
        elif self.bias == "std":
            weight = np.zeros(n)
            weight[self._candidates] = np.asarray(env.gp.std)[self._candidates]
        elif self._cache_kernels and self._scorer.fast and len(target_index):
            m = env.gp.count
            if len(self._point_node_cov) > m:  # the belief was rebuilt with fewer readings
                self._point_node_cov = np.empty((0, n))
            if len(self._point_node_cov) < m:
                fresh = _matern15(env.gp.points[len(self._point_node_cov):], self._coords, env.gp.length_scale)
                self._point_node_cov = np.concatenate([self._point_node_cov, fresh])
            cand = self._candidates
            weight = np.zeros(n)
            weight[cand] = self._scorer.single_point_gain(
                self._coords[cand], target_cov=self._node_grid_cov[np.ix_(cand, target_index - env.num_nodes)],
                point_cov=self._point_node_cov[:m][:, cand])
        else:
            weight = np.zeros(n)
            weight[self._candidates] = self._scorer.single_point_gain(self._coords[self._candidates])
        self._log_weight = self.bias_power * np.log(np.maximum(weight, 1e-300))

        # Incumbent: the direct route, then the warm start (previous plan's remaining waypoints).
        best_route = [cur, 0]
        best_score = self._score(best_route)
        if self.plan is not None:
            warm = [cur] + [w for w in self.plan[1:] if w != cur]
            warm, total = self._repair(warm, budget)
            for candidate in (warm, self._fill(warm, total, budget)[0]):
                score = self._score(candidate)
                if score < best_score:
                    best_route, best_score = candidate, score
        for it in range(self.iterations):
            if self.time_limit is not None and it > 0 and time.perf_counter() - started > self.time_limit:
                break
            if len(best_route) > 2 and self.rng.random() < self.perturb_prob:
                inner = best_route[1:-1]
                kept = [w for w, drop in zip(inner, self.rng.random(len(inner)) < self.removal_fraction)
                        if not drop]
                start = [cur] + kept + [0]
            else:
                start = [cur, 0]
            route, _ = self._fill(start, self._length(start), budget)
            score = self._score(route)
            if score < best_score:
                best_route, best_score = route, score
        if self.score_moves:
            best_route, best_score = self._score_every_move(obs, cur, budget, best_route, best_score)

        self.plan = best_route
        self.last_score = best_score
        row = np.asarray(obs["neighbors"])[cur]
        mask = np.asarray(obs["action_mask"]) > 0
        self.last_slot_scores = np.array([self._first_move_best.get(int(v), np.nan) if ok else np.nan
                                          for v, ok in zip(row, mask)])
        nxt = self._leg(best_route[0], best_route[1])[1]
        slot = int(np.flatnonzero(row == nxt)[0])
        if not mask[slot]:
            slot = self._fallback_slot(obs)
            self.plan = None
        return slot


def _truncate_polyline(coords: np.ndarray, length: float) -> np.ndarray:
    """The first ``length`` of the polyline ``coords`` (P, 2)."""
    seg = np.hypot(*(coords[1:] - coords[:-1]).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= length:
        return coords
    j = int(np.searchsorted(cum, length))  # cum[j-1] < length <= cum[j]
    frac = (length - cum[j - 1]) / seg[j - 1]
    end = coords[j - 1] + frac * (coords[j] - coords[j - 1])
    return np.concatenate([coords[:j], end[None, :]])
