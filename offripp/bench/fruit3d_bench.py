"""``offripp bench fruit3d``: the fruit3d env against its first implementation, and its belief
update against a refit-every-step reference.

Env: a greedy episode is played once on :class:`~offripp.envs.fruit3d.Fruit3DEnv`; its
actions are then replayed on :class:`~offripp.bench.reference_fruit3d.ReferenceFruit3DEnv`
(the first implementation) and on today's env in lock-step (step of one, step of the
other: the load of a shared machine falls on both alike), after one untimed pass (the
steady state of a collection, which reuses its env), and ``env.step`` is timed in CPU
seconds of this process. Every observation, reward and info of the two is compared byte for
byte (``env_bit_identical``).

Belief: the reference system refits a scikit-learn ``GaussianProcessRegressor`` on every measurement
after every step and predicts mean and std on the whole pose lattice (500,000 points at the
reference's 50^3 x 4) to find the high-information area and its trace T; about 1.3 s per
step for it (docs/design/fruit3d-reference.md §7).
Ours (:class:`~offripp.envs.fruit3d.belief.UtilityBelief`)
appends each measurement to a Cholesky factor and updates float32 lattice arrays in O(m T).
Both beliefs are fed the same per-step batches of the greedy episode (the poses our GP
holds, so exact duplicates, which ours skips, are left out of the reference as well) and
timed on the belief work only: ours ``UtilityBelief.add`` (update, area, T), the reference
fit + lattice predict + area + T. Agreement: the relative difference of T after every step.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import numpy as np

from offripp.collect import collect
from offripp.config import CollectConfig, Fruit3DConfig
from offripp.data.codecs import build_cache
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import dataset_sequences
from offripp.bench.reference_fruit3d import ReferenceFruit3DEnv
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.envs.fruit3d.belief import ALPHA, BETA, LENGTH_SCALE, THRESHOLD, UtilityBelief, pose_lattice
from offripp.envs import make_env
from offripp.nets.batch import episode_batches
from offripp.planners.greedy import GreedyPlanner


def _blas_limit(threads: int | None):
    if threads is None:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=int(threads), user_api="blas")


def _env_kwargs(lattice_size: int, budget: float) -> dict[str, Any]:
    return dict(Fruit3DConfig(lattice_size=lattice_size).env_kwargs(), budget=budget, invalid_action="raise",
                blas_threads=None)


def _greedy_episode(lattice_size: int, budget: float, seed: int,
                    max_steps: int | None) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[int]]:
    """Per-step (poses, utilities) batches our GP received, and the actions."""
    env = make_env(Fruit3DConfig(lattice_size=lattice_size), budget=budget, invalid_action="raise", blas_threads=None)
    planner = GreedyPlanner()
    obs, _ = env.reset(seed=seed)
    planner.reset(obs, env)
    batches = []
    actions = []
    held = 0
    while max_steps is None or len(actions) < max_steps:
        actions.append(int(planner.act(obs)))
        obs, _, terminated, truncated, _ = env.step(actions[-1])
        gp = env.belief.gp
        batches.append((gp.points[held:].copy(), gp.values[held:].copy()))
        held = gp.count
        if terminated or truncated:
            break
    return batches, actions


def _same(a: Any, b: Any) -> bool:
    """Byte-for-byte equality of observations, rewards and infos (nested dicts and tuples)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, float):
        return type(b) is float and np.float64(a).tobytes() == np.float64(b).tobytes()
    return type(a) is type(b) and a == b


def _timed_step(env: Fruit3DEnv, action: int) -> tuple[float, Any]:
    t0 = time.process_time()
    out = env.step(action)
    return time.process_time() - t0, out


def _compare_envs(lattice_size: int, budget: float, seed: int, actions: list[int],
                  repeats: int) -> tuple[float, float, bool]:
    """Best CPU seconds of the reference env and of ours over ``actions``, and whether every
    output was bit-identical. The two envs step in lock-step, so that the load of a shared
    machine falls on both alike; pass 0 is an untimed warm-up."""
    kwargs = _env_kwargs(lattice_size, budget)
    reference, ours = ReferenceFruit3DEnv(**kwargs), Fruit3DEnv(**kwargs)
    best_reference = best_ours = math.inf
    identical = True
    for repeat in range(repeats + 1):
        identical = identical and _same(ours.reset(seed=seed), reference.reset(seed=seed))
        seconds_reference = seconds_ours = 0.0
        for action in actions:
            dt_reference, out_reference = _timed_step(reference, action)
            dt_ours, out_ours = _timed_step(ours, action)
            seconds_reference += dt_reference
            seconds_ours += dt_ours
            identical = identical and _same(out_ours, out_reference)
        if repeat:
            best_reference = min(best_reference, seconds_reference)
            best_ours = min(best_ours, seconds_ours)
    return best_reference, best_ours, identical


# Where env.step spends its time: (label, the functions whose cumulative time it is).
PROFILE_PARTS = (
    ("camera (view, seen-set)", (("sensor.py", "measure"),)),
    ("belief: kernel rows to the lattice", (("gp.py", "_matern_to_targets"), ("belief.py", "_matern_to_targets"))),
    ("belief: projection rows (gemv), mean, variance", (("gp.py", "_update_targets"),
                                                        ("belief.py", "_update_targets"))),
    ("belief: high-information area and T", (("belief.py", "_summarise"), ("reference_fruit3d.py", "_summarise"))),
    ("graph resampling", (("graph.py", "sample"),)),
    ("observation (node features, budget, mask)", (("env.py", "observation"),)),
    ("info (rmse included)", (("env.py", "_info"),)),
)


def _profile_envs(lattice_size: int, budget: float, seed: int, actions: list[int]) -> dict[str, dict[str, float]]:
    """CPU ms per step of each part of ``env.step`` (:data:`PROFILE_PARTS`) and in all, for the
    reference env and ours, from one lock-step pass under cProfile after a warm-up pass."""
    import cProfile
    import pstats

    kwargs = _env_kwargs(lattice_size, budget)
    envs = {"reference": ReferenceFruit3DEnv(**kwargs), "ours": Fruit3DEnv(**kwargs)}
    profiles = {name: cProfile.Profile(time.process_time) for name in envs}
    for profiled in (False, True):
        for env in envs.values():
            env.reset(seed=seed)
        for action in actions:
            for name, env in envs.items():
                if profiled:
                    profiles[name].enable()
                env.step(action)
                if profiled:
                    profiles[name].disable()
    result = {}
    for name, profile in profiles.items():
        stats = pstats.Stats(profile).stats  # {(file, line, function): (cc, nc, tt, ct, callers)}

        def cumulative(targets) -> float:
            return sum(ct for (file, _, function), (_, _, _, ct, _) in stats.items()
                       if any(file.endswith(f"/{module}") and function == fn for module, fn in targets))

        parts = {label: 1e3 * cumulative(targets) / len(actions) for label, targets in PROFILE_PARTS}
        parts["env.step"] = 1e3 * cumulative((("env.py", "step"),)) / len(actions)
        result[name] = parts
    return result


def _replay_ours(belief: UtilityBelief, batches) -> tuple[float, list[float]]:
    belief.reset()  # one belief for all passes, as an env keeps its own across episodes
    traces = [belief.trace]
    elapsed = 0.0
    for poses, utilities in batches:
        t0 = time.perf_counter()
        belief.add(poses, utilities)
        elapsed += time.perf_counter() - t0
        traces.append(belief.trace)
    return elapsed, traces


def _replay_reference(lattice_size: int, batches) -> tuple[float, list[float]]:
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import Matern

    lattice = pose_lattice(lattice_size)
    traces = [float(len(lattice))]  # prior: std 1 everywhere, every point high-information
    poses = np.empty((0, 4))
    utilities = np.empty(0)
    elapsed = 0.0
    for new_poses, new_utilities in batches:
        t0 = time.perf_counter()
        if len(new_poses):
            poses = np.concatenate([poses, new_poses])
            utilities = np.concatenate([utilities, new_utilities])
        if len(poses):
            gp = GaussianProcessRegressor(Matern(length_scale=LENGTH_SCALE, nu=1.5), alpha=ALPHA,
                                          optimizer=None)
            gp.fit(poses, utilities)
            mean, std = gp.predict(lattice, return_std=True)
            high = mean + BETA * std >= THRESHOLD
            trace = float((std[high] ** 2).sum())
        else:
            trace = float(len(lattice))
        elapsed += time.perf_counter() - t0
        traces.append(trace)
    return elapsed, traces


def run_fruit3d_bench(lattice_size: int = 50, budget: float = 10.0, seed: int = 101,
                      steps: int | None = 12, repeats: int = 2,
                      blas_threads: int | None = 1, profile: bool = False) -> dict[str, Any]:
    """Time ``env.step`` of ``steps`` greedy steps (None: the whole episode), ours against the
    first implementation (CPU seconds), and the belief update, ours against the scikit-learn
    refit (wall seconds); the fastest of ``repeats`` runs of each is kept."""
    if lattice_size < 2:
        raise ValueError(f"lattice_size must be >= 2, got {lattice_size}")
    if repeats < 1 or (steps is not None and steps < 1):
        raise ValueError("repeats and steps must be >= 1")
    with _blas_limit(blas_threads):
        batches, actions = _greedy_episode(lattice_size, budget, seed, steps)
        played = len(actions)
        env_ref_s, env_ours_s, identical = _compare_envs(lattice_size, budget, seed, actions, repeats)
        parts = _profile_envs(lattice_size, budget, seed, actions) if profile else None
        belief = UtilityBelief(lattice_size)
        _replay_ours(belief, batches)  # warm-up
        ours_s = ref_s = math.inf
        ours_traces = ref_traces = []
        for _ in range(repeats):
            seconds, ours_traces = _replay_ours(belief, batches)
            ours_s = min(ours_s, seconds)
            seconds, ref_traces = _replay_reference(lattice_size, batches)
            ref_s = min(ref_s, seconds)
    ours_arr, ref_arr = np.asarray(ours_traces), np.asarray(ref_traces)
    rel = float(np.max(np.abs(ours_arr - ref_arr) / np.maximum(np.abs(ref_arr), 1e-12)))
    measurements = int(sum(len(p) for p, _ in batches))
    return {
        "lattice_size": int(lattice_size),
        "lattice_points": int(lattice_size) ** 3 * 4,
        "budget": float(budget),
        "seed": int(seed),
        "steps": int(played),
        "measurements": measurements,
        "repeats": int(repeats),
        "blas_threads": blas_threads,
        "ours_ms_per_step": 1e3 * ours_s / played,
        "ref_ms_per_step": 1e3 * ref_s / played,
        "speedup": ref_s / ours_s if ours_s > 0 else math.inf,
        "env_step_ms": 1e3 * env_ours_s / played,
        "env_step_ms_reference": 1e3 * env_ref_s / played,
        "env_speedup": env_ref_s / env_ours_s if env_ours_s > 0 else math.inf,
        "env_bit_identical": bool(identical),
        "env_profile_ms_per_step": parts,
        "max_rel_diff_trace": rel,
    }


def format_fruit3d_bench(result: dict[str, Any]) -> str:
    """A short side-by-side table of a :func:`run_fruit3d_bench` result."""
    return "\n".join([
        f"fruit3d bench: lattice {result['lattice_size']}^3 x 4 = {result['lattice_points']:,} points, "
        f"{result['steps']} greedy steps ({result['measurements']} measurements), budget {result['budget']:g}, "
        f"seed {result['seed']}, best of {result['repeats']}, {result['blas_threads']} BLAS thread(s)",
        f"  env.step, first implementation (reference): {result['env_step_ms_reference']:9.2f} CPU ms/step",
        f"  env.step, ours:                             {result['env_step_ms']:9.2f} CPU ms/step",
        f"  ratio:                                      {result['env_speedup']:9.2f}x "
        f"({'bit-identical' if result['env_bit_identical'] else 'OUTPUTS DIFFER'})",
        f"  belief update, ours (incremental, float32 lattice): {result['ours_ms_per_step']:9.2f} ms/step",
        f"  belief update, reference (sklearn refit + predict): {result['ref_ms_per_step']:9.2f} ms/step",
        f"  speedup:                                            {result['speedup']:9.1f}x",
        f"  max relative difference of T over the steps:        {result['max_rel_diff_trace']:9.2e}",
    ] + _format_profile(result.get("env_profile_ms_per_step")))


def _format_profile(parts: dict[str, dict[str, float]] | None) -> list[str]:
    if not parts:
        return []
    lines = ["  profile of env.step (cProfile, CPU ms per step):   reference      ours   ratio"]
    for label in [label for label, _ in PROFILE_PARTS] + ["env.step"]:
        ref, ours = parts["reference"][label], parts["ours"][label]
        lines.append(f"    {label:48s} {ref:9.2f} {ours:9.2f} {ref / ours if ours > 0 else math.inf:7.2f}x")
    return lines


# ----------------------------------------------------------------------------- dataset loading
def run_fruit3d_data_bench(episodes: int = 8, lattice_size: int = 50, seed: int = 0) -> dict[str, Any]:
    """Collect ``episodes`` greedy fruit3d episodes at budgets 7-9, then time one full pass of
    the training batches (:meth:`~offripp.data.reader.OfflineDataset.iter_episode_batches`)
    by replay (the verified env replay from the stored seeds) and from the state cache, on
    one core, side by side; with the cache's build rate and size per state."""
    import shutil
    import tempfile
    from pathlib import Path

    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="offripp-bench-fruit3d-data-"))
    try:
        config = CollectConfig(task="fruit3d", behaviour="greedy", episodes=episodes, seed=seed, workers=1,
                               episodes_per_shard=max(1, episodes // 2), fruit3d=Fruit3DConfig(lattice_size=lattice_size))
        collect(config, work, progress=False)
        dataset = OfflineDataset(work)

        def one_pass(use_cache: bool) -> tuple[int, float]:
            started = time.perf_counter()
            count = sum(batch.num_transitions for batch in
                        episode_batches(dataset_sequences(dataset, 0, seed, use_cache=use_cache), 256))
            return count, time.perf_counter() - started

        with _blas_limit(1):
            transitions, replay_s = one_pass(False)
            started = time.perf_counter()
            cache = build_cache(dataset, progress=False)
            build_s = time.perf_counter() - started
            cached, cached_s = one_pass(True)
    finally:
        torch.set_num_threads(threads)
        shutil.rmtree(work, ignore_errors=True)
    assert cached == transitions
    return {"lattice_size": lattice_size, "episodes": episodes, "transitions": transitions,
            "replay_transitions_per_s": transitions / replay_s, "cached_transitions_per_s": transitions / cached_s,
            "speedup": replay_s / cached_s, "cache_build_states_per_s": cache["states"] / build_s,
            "cache_bytes_per_state": cache["bytes"] / cache["states"],
            "paper_cache_gb": cache["bytes"] / episodes * 18500 / 1e9,
            "paper_epoch_replay_hours": transitions / episodes * 18500 / (transitions / replay_s) / 3600,
            "paper_epoch_cached_minutes": transitions / episodes * 18500 / (transitions / cached_s) / 60}


def format_fruit3d_data_bench(result: dict[str, Any]) -> str:
    return "\n".join([
        f"fruit3d dataset loading, {result['episodes']} greedy episodes ({result['transitions']} transitions), "
        f"lattice {result['lattice_size']}, one core, 256-transition episode batches:",
        f"  replay : {result['replay_transitions_per_s']:.0f} transitions/s (the verified env replay)",
        f"  cache  : {result['cached_transitions_per_s']:.0f} transitions/s ({result['speedup']:.1f}x), "
        f"built at {result['cache_build_states_per_s']:.0f} states/s, {result['cache_bytes_per_state'] / 1e3:.2f} kB/state",
        f"  18,500 episodes: cache {result['paper_cache_gb']:.2f} GB; one epoch's loading "
        f"{result['paper_epoch_replay_hours']:.1f} h by replay, {result['paper_epoch_cached_minutes']:.1f} min cached",
    ])
