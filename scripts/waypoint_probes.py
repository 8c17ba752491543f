"""Probes of the waypoint planner on the light protocol's instances (docs/results.md, "The
waypoint student on onnxruntime"): where a decision's time goes, how far its picks lie, and
variants that did not play better.

    python scripts/waypoint_probes.py profile [--budget 10 --episodes 6]   # time per decision, encoder share
    python scripts/waypoint_probes.py ranks                                # the picks' rank by distance
    python scripts/waypoint_probes.py nearest [--count 64]                 # only the nearest reachable nodes
    python scripts/waypoint_probes.py far                                  # no direct neighbours
    python scripts/waypoint_probes.py guided                               # RAOr with the student's waypoint

Every probe plays the 50 protocol instances per budget (6, 8, 10; seed 0, 400 nodes) but
``profile``, one process, one torch thread, and prints its numbers. ``--model`` picks the
network (default the shipped student on onnxruntime; ``profile`` and ``ranks``: in PyTorch).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
from typing import Any

import numpy as np
import torch
from scipy.sparse.csgraph import dijkstra

from offripp.config import EvalConfig
from offripp.envs.light import evaluation_seed
from offripp.eval.runner import _run_light_episode, make_tasks
from offripp.planners import make_planner
from offripp.planners.raor import RAOrPlanner
from offripp.planners.waypoint import WaypointPlanner

TORCH_MODEL = "models/bc/light-raor-waypoints"
ONNX_MODEL = "models/bc/light-raor-waypoints/model.onnx"


def protocol(budgets: tuple[float, ...] = (6.0, 8.0, 10.0), episodes: int = 50) -> EvalConfig:
    return EvalConfig(methods=["greedy"], budgets=list(budgets), episodes=episodes, workers=1, pictures=False)


def play(config: EvalConfig, build: Any) -> list[Any]:
    """Every instance of ``config`` with the planner ``build(seed)`` makes; the result rows."""
    rows = []
    for task in make_tasks(config, None):
        seed = evaluation_seed(task.seed, task.episode)
        rows.append(_run_light_episode(task, build(seed), seed))
    return rows


def report(rows: list[Any]) -> None:
    for budget in sorted({row.budget for row in rows}):
        group = [row for row in rows if row.budget == budget]
        print(f"B = {budget:g}: Tr(P) {np.mean([r.cov_trace for r in group]):.2f}, "
              f"{np.mean([r.planning_time_s for r in group]):.3f} s per trajectory")


def waypoint(model: str) -> WaypointPlanner:
    planner = make_planner(f"waypoint:{model}")
    assert isinstance(planner, WaypointPlanner)
    return planner


def restricted(model: str, narrow: Any) -> WaypointPlanner:
    """The waypoint planner of ``model`` whose candidates ``narrow(obs, cur, reachable, distance)`` keeps."""
    planner = waypoint(model)
    planner.candidate_nodes = narrow  # type: ignore[method-assign]
    return planner


class _RankRecorder:
    """Wraps a waypoint planner's candidate choice: the rank, by path length from the robot,
    of every picked node among the candidates."""

    def __init__(self) -> None:
        self.ranks: list[int] = []
        self.counts: list[int] = []
        self.neighbours = 0  # picks one edge away

    def planner(self, model: str) -> WaypointPlanner:
        planner = waypoint(model)
        network = planner.network
        decide = network.decide

        def recording(obs: dict[str, Any], state: Any, candidates: np.ndarray) -> Any:
            scores, after = decide(obs, state, candidates)
            self.counts.append(len(candidates))
            if len(candidates):
                cur = int(obs["current_node"])
                pick = candidates[int(np.argmax(scores))]
                # the planner's own path lengths (no leg through the destination)
                distance = dijkstra(self.graph.adjacency_avoiding_destination, directed=True, indices=cur)
                order = candidates[np.argsort(distance[candidates], kind="stable")]
                self.ranks.append(int(np.flatnonzero(order == pick)[0]))
                self.neighbours += int(pick in np.asarray(obs["neighbors"])[cur])
            return scores, after

        network.decide = recording  # type: ignore[method-assign]
        reset = planner.reset

        def resetting(obs: dict[str, Any], env: Any = None) -> None:
            self.graph = env.graph
            reset(obs, env)

        planner.reset = resetting  # type: ignore[method-assign]
        return planner


class WaypointProposalRAOr(RAOrPlanner):
    """RAOr whose per-move routes are one route through each node of ``proposals`` (then its
    fill), in place of ``score_moves``' route per feasible first move."""

    proposals: tuple[int, ...] = ()

    def _score_every_move(self, obs: dict[str, Any], cur: int, budget: float, best_route: list[int],
                          best_score: float) -> tuple[list[int], float]:
        metric = self._metric
        for node in self.proposals:
            rest = budget - metric[cur, node]
            if node in (cur, 0) or metric[node, 0] > rest:
                continue
            tail, _ = self._fill([node, 0], float(metric[node, 0]), rest)
            route = [cur] + tail
            score = self._score(route)
            if score < best_score:
                best_route, best_score = route, score
        return best_route, best_score


class WaypointGuidedRAOr:
    """At every move the student keeps (or re-chooses) its waypoint and RAOr, with
    ``iterations`` routes of its own, scores one more route through it; RAOr's best first move
    is executed. ``overruled`` counts the moves where RAOr's differs from the student's."""

    uses_pos_encoding = True

    def __init__(self, model: str, iterations: int, seed: int) -> None:
        self.student = waypoint(model)
        self.solver = WaypointProposalRAOr(iterations=iterations, seed=seed, score_moves=True)
        self.name = f"waypoint-guided RAOr ({iterations} iterations)"
        self.moves = self.overruled = 0

    def reset(self, obs: dict[str, Any], env: Any = None) -> None:
        self.student.reset(obs, env)
        self.solver.reset(obs, env)

    def act(self, obs: dict[str, Any]) -> int:
        own = self.student.act(obs)
        self.solver.proposals = (self.student.route[-1],)
        slot = self.solver.act(obs)
        self.moves += 1
        self.overruled += int(slot != own)
        return slot


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("probe", choices=["profile", "ranks", "nearest", "far", "guided"])
    parser.add_argument("--model", help="waypoint network (a run folder, checkpoint or .onnx)")
    parser.add_argument("--budget", type=float, default=10.0, help="profile: the budget (default 10)")
    parser.add_argument("--episodes", type=int, help="instances per budget (default 50; profile: 6)")
    parser.add_argument("--count", type=int, default=64, help="nearest: how many reachable nodes (default 64)")
    parser.add_argument("--iterations", type=int, default=0, help="guided: RAOr's own routes per move (default 0)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    in_torch = args.probe in ("profile", "ranks")
    model = args.model or (TORCH_MODEL if in_torch else ONNX_MODEL)
    if args.probe == "profile":
        config = protocol((args.budget,), args.episodes or 6)
        profiler = cProfile.Profile()
        planners: list[WaypointPlanner] = []

        def build(seed: int) -> WaypointPlanner:
            planners.append(waypoint(model))
            return planners[-1]

        play(protocol((args.budget,), 1), build)  # warm-up
        planners.clear()
        profiler.enable()
        rows = play(config, build)
        profiler.disable()
        stats = pstats.Stats(profiler)
        total = sum(row.planning_time_s for row in rows)
        decisions = sum(planner.decisions for planner in planners)
        encoder = sum(value[3] for key, value in stats.stats.items() if key[2] == "rows_embeddings")
        print(f"{decisions} decisions, {1e3 * total / decisions:.1f} ms each; the encoder "
              f"(CatnippTrunk.rows_embeddings) {100 * encoder / total:.0f}% of the planning time")
        report(rows)
        return 0
    config = protocol(episodes=args.episodes or 50)
    if args.probe == "ranks":
        recorder = _RankRecorder()
        report(play(config, lambda seed: recorder.planner(model)))
        ranks = np.asarray(recorder.ranks)
        print(f"{len(ranks)} picks: rank by path length among the candidates, median {np.median(ranks):.0f}, "
              f"90th percentile {np.percentile(ranks, 90):.0f}, 99th {np.percentile(ranks, 99):.0f}; "
              f"candidates per decision {np.mean(recorder.counts):.0f} on average; "
              f"{100 * recorder.neighbours / len(ranks):.0f}% of the picks one edge away")
        return 0
    if args.probe == "nearest":
        def nearest(obs: dict[str, Any], cur: int, reachable: np.ndarray, distance: np.ndarray) -> np.ndarray:
            return np.sort(reachable[np.argsort(distance[reachable], kind="stable")[: args.count]])

        report(play(config, lambda seed: restricted(model, nearest)))
    elif args.probe == "far":
        def far(obs: dict[str, Any], cur: int, reachable: np.ndarray, distance: np.ndarray) -> np.ndarray:
            kept = reachable[~np.isin(reachable, np.asarray(obs["neighbors"])[cur])]
            return kept if len(kept) else reachable

        report(play(config, lambda seed: restricted(model, far)))
    else:
        guides: list[WaypointGuidedRAOr] = []

        def guided(seed: int) -> WaypointGuidedRAOr:
            guides.append(WaypointGuidedRAOr(model, args.iterations, seed))
            return guides[-1]

        report(play(config, guided))
        print(f"RAOr overruled the student on {100 * sum(g.overruled for g in guides) / sum(g.moves for g in guides):.0f}% "
              "of the moves")
    return 0


if __name__ == "__main__":
    sys.exit(main())
