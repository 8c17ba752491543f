"""``offripp bench deploy``: what one decision of a robot's planner costs, on one CPU core.

Side by side in one run, pinned to one core (``os.sched_setaffinity``, one torch thread,
one onnxruntime thread, one BLAS thread), batch 1, 402 nodes:

1. A mission of the shipped expert through :class:`~offripp.deploy.OnlinePlanner` on the
   evaluation instance 0 at budget 8 (1.5 m arena), the readings taken where the simulator
   measures. Per decision: the GP belief update, the observation (snapping, budget
   feature, mask), the planner.
2. The network alone on the mission's recorded decisions (each with its recorded LSTM
   state): PyTorch's network as the planners run it (``observations_to_input`` +
   forward, which computes the encoder past its keys and values only for the 2 + k node
   rows a decision reads, ``CatnippTrunk.rows_needed``), the same network with every
   node's row (``rows_needed`` off: the network as specified, the cost before), and the
   exported graph in onnxruntime (feeds + ``session.run``); interleaved, best of
   ``repeats`` per decision, averaged.
3. The same core's dense float32 matmul rate (1024 x 1024, the best of numpy and torch),
   the FLOPs per decision as run and with every node's row
   (``torch.utils.flop_counter``: matmuls, 2 per multiply-add) and the rates achieved.
4. A waypoint network (default the shipped ``models/bc/light-raor-waypoints``) on the
   same observations: one decision in PyTorch as the waypoint planner runs it (the
   decision rows and the candidates' rows; the candidates: the nodes the budget feature
   allows) and its export on onnxruntime (every node's score), and the export's FLOPs.
5. The HTTP round trip of ``offripp serve`` on loopback (the service in its own process,
   pinned to the same core as the client): client wall time of a ``measurements``
   request minus the decision time the server reports, with the greedy planner so that
   the decision itself is small.

``offripp bench deploy --load`` instead runs a bounded load test (:func:`load_test`):
``offripp serve`` with its default limits (but no per-address cap: the robots share the
loopback address) and planner in its own process, and as many simulated robots as
missions, one thread each on the same machine, each creating its mission and then sending
``posts`` measurements requests (with ``seq``), each after a pause standing for the drive
to the waypoint, with readings of a light field along the way. It reports the latency percentiles of creations and of measurements requests, the
throughput and every error (any answer but 2xx, or no answer).
"""

from __future__ import annotations

import copy
import math
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from offripp.bench.timing import cpu_flags, cpu_name, matmul_gflops
from offripp.deploy import MissionConfig, OnlinePlanner
from offripp.deploy.export import (INPUT_NAMES, DecisionGraph, WaypointGraph, checkpoint_file, export_onnx,
                                   load_for_export, with_matmul_attention)
from offripp.deploy.onnx_runtime import OnnxPlanner
from offripp.envs.light import GaussianMixtureField, Instance, evaluation_seed
from offripp.envs.light.measurements import place_measurements
from offripp.nets import observations_to_input
from offripp.parallel import blas_controller
from offripp.planners.catnipp import TorchWaypointNetwork
from offripp.planners.waypoint import OnnxWaypointNetwork
from offripp.shipped import resolve_model_path

SIDE = 1.5


def record_mission(model: str, onnx_path: Path, num_nodes: int) -> tuple[OnlinePlanner, list[dict[str, Any]],
                                                                           list[np.ndarray]]:
    """The expert's mission on evaluation instance 0 (budget 8 = 12 m), in the online API
    with the ONNX planner; returns the planner, the observations it decided on and the
    LSTM state before each decision."""
    seed = evaluation_seed(0, 0)
    instance = Instance.sample(seed, num_nodes, budget=8.0, start=(0.0, 0.0), destination=(1.0, 1.0))
    field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
    online = OnlinePlanner.from_spec(f"onnx:{onnx_path}", config=MissionConfig(alpha=1e-10))
    planner: OnnxPlanner = online.planner
    observations: list[dict[str, Any]] = []
    states: list[np.ndarray] = []
    act = planner.act

    def recording_act(obs: dict[str, Any]) -> int:
        observations.append(obs)
        states.append(np.concatenate([planner.hidden, planner.cell]))
        return act(obs)

    planner.act = recording_act
    decision = online.start(arena=(0, 0, SIDE, SIDE), start=(0, 0), destination=(SIDE, SIDE), budget=8.0 * SIDE,
                            num_nodes=num_nodes, seed=seed)
    coords, current, residual = instance.node_coords, 1, 0.0
    while not decision.done:
        points, residual = place_measurements(coords[current], coords[decision.node], residual, 0.2)
        for point, value in zip(points, field(points)):
            online.observe(point * SIDE, value)
        current = decision.node
        decision = online.next_waypoint(coords[current] * SIDE)
    planner.act = act
    return online, observations, states


def time_networks(model: str, onnx_path: Path, observations: list[dict[str, Any]], states: list[np.ndarray],
                  repeats: int) -> dict[str, float]:
    """Mean over decisions of the best-of-``repeats`` wall time: PyTorch's network as the
    planners run it, the same with every node's row, and the exported graph in
    onnxruntime; and the FLOPs per decision of the first two."""
    net, kind, _ = load_for_export(model)
    net.eval()
    all_nodes = copy.deepcopy(net)
    all_nodes.trunk.rows_needed = False
    planner = OnnxPlanner(onnx_path, threads=1)
    best = {name: [float("inf")] * len(observations) for name in ("torch", "torch_all_nodes", "onnx")}
    with torch.no_grad():
        for _ in range(max(1, repeats)):
            for i, (obs, state) in enumerate(zip(observations, states)):
                hidden, cell = torch.from_numpy(state[:1].copy()), torch.from_numpy(state[1:].copy())
                started = time.perf_counter()
                net(observations_to_input([obs], hidden, cell))
                best["torch"][i] = min(best["torch"][i], time.perf_counter() - started)
                started = time.perf_counter()
                all_nodes(observations_to_input([obs], hidden, cell))
                best["torch_all_nodes"][i] = min(best["torch_all_nodes"][i], time.perf_counter() - started)
                planner.hidden, planner.cell = state[:1], state[1:]
                started = time.perf_counter()
                planner.forward(obs)
                best["onnx"][i] = min(best["onnx"][i], time.perf_counter() - started)
    x = observations_to_input([observations[0]], *net.initial_state(1))
    inputs = (x.node_features, x.pos_encoding, x.budget_feature, x.current, x.neighbor_slots, x.action_mask, x.hidden,
              x.cell)
    times = {f"{name}_ms": 1e3 * statistics.fmean(values) for name, values in best.items()}
    return {**times, "flops": network_flops(net, kind, inputs, rows_needed=True),
            "all_nodes_flops": network_flops(net, kind, inputs, rows_needed=False)}


def time_waypoint_network(model: str, onnx_path: Path, observations: list[dict[str, Any]],
                          repeats: int) -> dict[str, float]:
    """A waypoint network (``BCConfig.waypoint_steps``, the waypoint planner's) on the same
    recorded observations: mean over decisions of the best-of-``repeats`` wall time of one
    decision in PyTorch (``TorchWaypointNetwork.decide``: the decision rows and the reachable
    candidates' rows) and on onnxruntime (the exported graph, every node's score), the
    candidates being the nodes the budget feature allows (close to the planner's reachable
    set, whose paths avoid the destination and keep a margin);
    the FLOPs of the exported graph (every node's row) and the mean candidate count."""
    torch_network = TorchWaypointNetwork(checkpoint_file(model))
    onnx_network = OnnxWaypointNetwork(onnx_path, threads=1)
    candidates = []
    for obs in observations:
        allowed = np.asarray(obs["budget_feature"])[:, 0] > 0
        allowed[[int(obs["current_node"]), 0]] = False
        candidates.append(np.flatnonzero(allowed))
    best = {name: [float("inf")] * len(observations) for name in ("torch", "onnx")}
    state_torch, state_onnx = torch_network.initial_state(), onnx_network.initial_state()
    for _ in range(max(1, repeats)):
        for i, (obs, nodes) in enumerate(zip(observations, candidates)):
            started = time.perf_counter()
            torch_network.decide(obs, state_torch, nodes)
            best["torch"][i] = min(best["torch"][i], time.perf_counter() - started)
            started = time.perf_counter()
            onnx_network.decide(obs, state_onnx, nodes)
            best["onnx"][i] = min(best["onnx"][i], time.perf_counter() - started)
    x = observations_to_input([observations[0]], *torch_network.initial_state())
    graph = WaypointGraph(with_matmul_attention(copy.deepcopy(torch_network.net))).eval()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        graph(*[getattr(x, name) for name in INPUT_NAMES])
    return {"waypoint_torch_ms": 1e3 * statistics.fmean(best["torch"]),
            "waypoint_onnx_ms": 1e3 * statistics.fmean(best["onnx"]),
            "waypoint_gflop": float(counter.get_total_flops()) / 1e9,
            "waypoint_candidates": statistics.fmean(len(nodes) for nodes in candidates)}


def network_flops(net: torch.nn.Module, kind: str, inputs: tuple[torch.Tensor, ...], rows_needed: bool) -> float:
    """FLOPs of one decision (2 per multiply-add of every matmul), as the network runs
    (``rows_needed``) or with every node's row. Counted on a copy whose attention is
    written as matmuls: ``FlopCounterMode`` does not see inside the fused CPU attention
    kernel the network itself uses, which would leave out the n x n attention products."""
    graph = DecisionGraph(with_matmul_attention(copy.deepcopy(net)), kind, rows_needed=rows_needed).eval()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        graph(*inputs)
    return float(counter.get_total_flops())


@contextmanager
def serve_process(planners: list[str], args: tuple[str, ...] = ()) -> Iterator[str]:
    """``offripp serve`` in its own process on a free loopback port with a temporary state
    directory, as users run it (a server thread inside the client's process would share
    its interpreter lock and measure that contention instead); yields its URL once it
    answers, stops it afterwards."""
    import httpx

    with socket.socket() as probe:  # a free loopback port for the service
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [sys.executable, "-m", "offripp.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    for spec in planners:
        command += ["--planner", spec]
    with tempfile.TemporaryDirectory() as state:
        server = subprocess.Popen([*command, "--state-dir", state, *args], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    httpx.get(url + "/v1/health", timeout=5.0).raise_for_status()
                    break
                except httpx.TransportError:
                    if server.poll() is not None or time.monotonic() > deadline:
                        raise RuntimeError(f"offripp serve did not start: {server.stderr.read()}") from None
                    time.sleep(0.05)
            yield url
        finally:
            server.terminate()
            server.wait(timeout=30)


def http_round_trip(requests: int = 40) -> dict[str, float]:
    """Loopback round trip of ``offripp serve`` minus the server's decision time (greedy),
    the service in its own process (on the same core as this client when the bench is
    pinned)."""
    import httpx

    overheads, totals = [], []
    with serve_process(["greedy"]) as base, httpx.Client(base_url=base, timeout=30.0) as client:
        body = {"arena": [0, 0, SIDE, SIDE], "start": [0, 0], "destination": [SIDE, SIDE], "budget": 1e3,
                "num_nodes": 400, "seed": 1}
        created = client.post("/v1/missions", json=body).json()
        headers = {"Authorization": f"Bearer {created['token']}"}
        url = f"/v1/missions/{created['mission_id']}/measurements"
        waypoint = created["waypoint"]
        for i in range(requests):
            sample = {"position": waypoint, "value": 0.5}
            started = time.perf_counter()
            answer = client.post(url, headers=headers, json={"position": waypoint, "samples": [sample]})
            total = 1e3 * (time.perf_counter() - started)
            data = answer.json()
            if i >= 5:  # warm connection and code paths
                totals.append(total)
                overheads.append(total - data["decision_ms"])
            waypoint = data["waypoint"]
    return {"http_overhead_ms": statistics.median(overheads), "http_overhead_min_ms": min(overheads),
            "http_total_ms": statistics.median(totals)}


def _percentile(values: list[float], q: float) -> float:
    """The q-th percentile (nearest rank) of ``values``; NaN for none."""
    if not values:
        return float("nan")
    ranked = sorted(values)
    return ranked[max(0, math.ceil(q / 100 * len(ranked)) - 1)]


def load_test(planner: str, missions: int = 50, posts: int = 20, pause_s: float = 1.0, readings: int = 5,
              num_nodes: int = 400) -> dict[str, Any]:
    """``missions`` simulated robots at once against one ``offripp serve`` (its default
    limits but no per-address cap, ``planner``): each creates a mission on a 1.5 m arena
    with a 12 m budget, then sends up to ``posts`` measurements requests, each after
    ``pause_s`` (the drive to the waypoint), with ``readings`` readings of the instance's
    light field along the leg.
    Returns latency percentiles (ms), throughput and errors."""
    import httpx

    creations: list[float] = []
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()

    def robot(index: int, url: str) -> None:
        seed = evaluation_seed(0, index)
        instance = Instance.sample(seed, num_nodes, budget=8.0, start=(0.0, 0.0), destination=(1.0, 1.0))
        field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
        body = {"arena": [0.0, 0.0, SIDE, SIDE], "start": [0.0, 0.0], "destination": [SIDE, SIDE],
                "budget": 8.0 * SIDE, "num_nodes": num_nodes, "seed": seed}
        try:
            with httpx.Client(base_url=url, timeout=120.0) as client:
                started = time.perf_counter()
                answer = client.post("/v1/missions", json=body)
                with lock:
                    creations.append(1e3 * (time.perf_counter() - started))
                if answer.status_code != 201:
                    raise RuntimeError(f"create: {answer.status_code} {answer.text[:200]}")
                created = answer.json()
                headers = {"Authorization": f"Bearer {created['token']}"}
                here, data = np.zeros(2), created
                for seq in range(1, posts + 1):
                    if data["done"]:
                        break
                    time.sleep(pause_s)
                    target = np.asarray(data["waypoint"])
                    points = here + np.linspace(0.0, 1.0, readings + 1)[1:, None] * (target - here)
                    values = field(points / SIDE)
                    request = {"position": target.tolist(), "seq": seq,
                               "samples": [{"position": p.tolist(), "value": float(v)} for p, v in zip(points, values)]}
                    started = time.perf_counter()
                    answer = client.post(f"/v1/missions/{created['mission_id']}/measurements", headers=headers,
                                         json=request)
                    with lock:
                        latencies.append(1e3 * (time.perf_counter() - started))
                    if answer.status_code != 200:
                        raise RuntimeError(f"measurements: {answer.status_code} {answer.text[:200]}")
                    here, data = target, answer.json()
        except Exception as err:  # every failure is a finding of the bench
            with lock:
                errors.append(f"robot {index}: {err}")

    # every simulated robot has the loopback address, as behind a proxy: no per-address cap
    with serve_process([planner], ("--max-inflight-per-client", "0")) as url:
        started = time.perf_counter()
        threads = [threading.Thread(target=robot, args=(i, url)) for i in range(missions)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        wall = time.perf_counter() - started
    return {"planner": planner, "missions": missions, "posts_per_mission": posts, "pause_s": pause_s,
            "readings_per_post": readings, "requests": len(creations) + len(latencies), "errors": len(errors),
            "error_messages": errors[:10], "create_p50_ms": _percentile(creations, 50),
            "create_p95_ms": _percentile(creations, 95), "post_p50_ms": _percentile(latencies, 50),
            "post_p95_ms": _percentile(latencies, 95), "post_max_ms": max(latencies, default=float("nan")),
            "posts": len(latencies), "wall_s": wall, "throughput_per_s": (len(creations) + len(latencies)) / wall,
            "cpu": cpu_name(), "cores": os.cpu_count()}


def format_load_test(result: dict[str, Any]) -> str:
    """The Markdown table of docs/deploy.md's load test."""
    lines = [f"{result['missions']} missions x {result['posts_per_mission']} posts, planner {result['planner']}, "
             f"{result['pause_s']:g} s between a robot's posts, {result['readings_per_post']} readings per post; "
             f"{result['cpu']}, {result['cores']} cores", "",
             "| requests | errors | create p50 / p95 (ms) | post p50 / p95 / max (ms) | requests/s |",
             "|---:|---:|---:|---:|---:|",
             f"| {result['requests']} | {result['errors']} | {result['create_p50_ms']:.0f} / "
             f"{result['create_p95_ms']:.0f} | {result['post_p50_ms']:.0f} / {result['post_p95_ms']:.0f} / "
             f"{result['post_max_ms']:.0f} | {result['throughput_per_s']:.1f} |"]
    lines += [f"error: {message}" for message in result["error_messages"]]
    return "\n".join(lines)


def run_deploy_bench(checkpoint: str = "models/light/catnipp-expert.pt", num_nodes: int = 400, repeats: int = 3,
                     http: bool = True, core: int | None = None,
                     waypoint_model: str | None = "models/bc/light-raor-waypoints") -> dict[str, Any]:
    """Every measurement of the module docstring; returns a dict. The process runs pinned
    to ``core`` (default: the last one it may use) and with one torch thread while it
    measures; both are restored afterwards. ``waypoint_model`` (None: skipped) adds a
    waypoint network's decision on the same observations (:func:`time_waypoint_network`)."""
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    threads = torch.get_num_threads()
    if affinity is not None:
        core = sorted(affinity)[-1] if core is None else core
        os.sched_setaffinity(0, {core})
    torch.set_num_threads(1)
    try:
        return _measure(checkpoint, num_nodes, repeats, http, core, waypoint_model)
    finally:
        torch.set_num_threads(threads)
        if affinity is not None:
            os.sched_setaffinity(0, affinity)


def _measure(checkpoint: str, num_nodes: int, repeats: int, http: bool, core: int | None,
             waypoint_model: str | None) -> dict[str, Any]:
    if waypoint_model is not None:  # before any measurement, not after them all
        waypoint_model = str(resolve_model_path(waypoint_model))
        if not checkpoint_file(waypoint_model).is_file():
            raise FileNotFoundError(f"waypoint network not found: {waypoint_model} (--waypoint-model none skips it)")
    with blas_controller().limit(limits=1, user_api="blas"), tempfile.TemporaryDirectory() as folder:
        onnx_path = export_onnx(checkpoint, Path(folder) / "model.onnx")
        online, observations, states = record_mission(checkpoint, onnx_path, num_nodes)
        decisions = online.decisions
        network = time_networks(checkpoint, onnx_path, observations, states, repeats)
        gflops = matmul_gflops()
        result: dict[str, Any] = {
            "cpu": cpu_name(), "cpu_flags": cpu_flags(), "core": core, "nodes": num_nodes + 2,
            "decisions": len(observations), "torch": torch.__version__,
            "onnxruntime": __import__("onnxruntime").__version__,
            "belief_ms": statistics.fmean(d.belief_ms for d in decisions),
            "observation_ms": statistics.fmean(d.observation_ms for d in decisions),
            "network_torch_ms": network["torch_ms"], "network_onnx_ms": network["onnx_ms"],
            "network_torch_all_nodes_ms": network["torch_all_nodes_ms"],
            "network_gflop": network["flops"] / 1e9, "all_nodes_gflop": network["all_nodes_flops"] / 1e9,
            "matmul_gflops": gflops,
        }
        result["speedup_onnx"] = result["network_torch_ms"] / result["network_onnx_ms"]
        result["speedup_rows_needed"] = result["network_torch_all_nodes_ms"] / result["network_torch_ms"]
        result["torch_gflops"] = network["flops"] / 1e6 / result["network_torch_ms"]
        result["all_nodes_torch_gflops"] = network["all_nodes_flops"] / 1e6 / result["network_torch_all_nodes_ms"]
        result["onnx_gflops"] = network["flops"] / 1e6 / result["network_onnx_ms"]
        result["decision_onnx_ms"] = result["belief_ms"] + result["observation_ms"] + result["network_onnx_ms"]
        result["decision_torch_ms"] = result["belief_ms"] + result["observation_ms"] + result["network_torch_ms"]
        if waypoint_model is not None:
            waypoint_onnx = export_onnx(waypoint_model, Path(folder) / "waypoint.onnx")
            result.update(time_waypoint_network(waypoint_model, waypoint_onnx, observations, repeats))
            result["waypoint_model"] = str(waypoint_model)
            result["waypoint_speedup_onnx"] = result["waypoint_torch_ms"] / result["waypoint_onnx_ms"]
            result["waypoint_onnx_gflops"] = result["waypoint_gflop"] * 1e3 / result["waypoint_onnx_ms"]
        if http:
            result.update(http_round_trip())
    return result


def format_deploy_bench(result: dict[str, Any]) -> str:
    """The Markdown table of docs/deploy.md."""
    rows = [
        ("GP belief update", f"{result['belief_ms']:.2f}", f"{result['belief_ms']:.2f}"),
        ("observation (snap, budget feature, mask)", f"{result['observation_ms']:.2f}",
         f"{result['observation_ms']:.2f}"),
        ("network", f"{result['network_torch_ms']:.2f}", f"{result['network_onnx_ms']:.2f}"),
        ("**whole decision**", f"**{result['decision_torch_ms']:.2f}**", f"**{result['decision_onnx_ms']:.2f}**"),
    ]
    if "http_overhead_ms" in result:
        rows.append(("HTTP round trip on top (loopback), median (min)", "",
                     f"{result['http_overhead_ms']:.2f} ({result['http_overhead_min_ms']:.2f})"))
    lines = [f"CPU: {result['cpu']} ({', '.join(result['cpu_flags']) or 'no AVX flags'}), one core (#{result['core']}), "
             f"batch 1, {result['nodes']} nodes, {result['decisions']} decisions; torch {result['torch']}, "
             f"onnxruntime {result['onnxruntime']}", "",
             "| per decision (ms) | PyTorch | onnxruntime |", "|---|---:|---:|"]
    lines += [f"| {name} | {a} | {b} |" for name, a, b in rows]
    matmul = result["matmul_gflops"]
    lines += ["", f"onnxruntime runs the network {result['speedup_onnx']:.2f}x faster than PyTorch. This core's dense "
              f"float32 matmul: {matmul:.1f} GFLOP/s. The network computes a decision from the 2 + k node rows it "
              f"reads: {result['network_gflop']:.3f} GFLOP per decision, {result['torch_gflops']:.1f} GFLOP/s in "
              f"PyTorch ({100 * result['torch_gflops'] / matmul:.0f}%), {result['onnx_gflops']:.1f} GFLOP/s in "
              f"onnxruntime ({100 * result['onnx_gflops'] / matmul:.0f}%). With every node's row (the network as "
              f"specified, {result['all_nodes_gflop']:.3f} GFLOP) PyTorch takes "
              f"{result['network_torch_all_nodes_ms']:.2f} ms ({result['all_nodes_torch_gflops']:.1f} GFLOP/s), "
              f"{result['speedup_rows_needed']:.2f}x the time."]
    if "waypoint_onnx_ms" in result:
        lines += ["", f"A waypoint network ({result['waypoint_model']}) on the same observations scores every node "
                  f"the budget allows ({result['waypoint_candidates']:.0f} on average): "
                  f"{result['waypoint_torch_ms']:.2f} ms per decision in PyTorch (the decision rows and the "
                  f"candidates' rows), {result['waypoint_onnx_ms']:.2f} ms on onnxruntime (every node's row, "
                  f"{result['waypoint_gflop']:.3f} GFLOP: {result['waypoint_onnx_gflops']:.1f} GFLOP/s, "
                  f"{100 * result['waypoint_onnx_gflops'] / matmul:.0f}% of the matmul rate), "
                  f"{result['waypoint_speedup_onnx']:.2f}x faster."]
    return "\n".join(lines)


__all__ = ["format_deploy_bench", "format_load_test", "http_round_trip", "load_test", "network_flops",
           "run_deploy_bench", "serve_process", "time_waypoint_network"]
