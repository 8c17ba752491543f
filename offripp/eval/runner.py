"""Evaluation runs: every method on the same seeded instances, one task per episode.

Protocol (CAtNIPP reference): start (0, 0), destination (1, 1), ``num_nodes`` PRM points,
a fixed budget, instance ``i`` drawn with :func:`~offripp.envs.light.evaluation_seed`.

Timing, identical for every method: ``planning_time_s`` is the wall time spent inside the
planner's ``reset`` and ``act`` calls; ``env_time_s`` is the wall time of ``env.step`` (the
real measurements, GP update, area and Tr(P)), reported separately and never counted as
planning. Quality metrics do not depend on the executor: tasks are seeded per episode, so
local processes, a single process and Ray give identical rows apart from the timings.
"""

from __future__ import annotations

import csv
import os
import re
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, fields
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm.auto import tqdm

from offripp.config import EnvConfig, EvalConfig
from offripp.envs.light import Instance, LightIntensityEnv, evaluation_seed
from offripp.planners import make_planner, validate_method

RESULT_COLUMNS = ["method", "budget", "episode", "seed", "cov_trace", "rmse", "success",
                  "planning_time_s", "steps"]


@dataclass
class EpisodeResult:
    """One evaluation episode (the first nine fields are the results.csv contract)."""

    method: str
    budget: float
    episode: int
    seed: int
    cov_trace: float
    rmse: float
    success: bool
    planning_time_s: float
    steps: int
    env_time_s: float
    path_length: float
    remaining_budget: float
    episode_return: float
    picture: str = ""


@dataclass(frozen=True)
class EvalTask:
    method: str
    budget: float
    episode: int
    seed: int
    env: dict[str, Any]
    picture_path: str = ""
    gif_path: str = ""


def method_slug(method: str) -> str:
    """A file-name-safe version of a method spec."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", method).strip("-")


def evaluation_instance(env_config: EnvConfig, budget: float, episode: int, base_seed: int) -> Instance:
    """The protocol instance ``episode`` at ``budget``."""
    return Instance.sample(evaluation_seed(base_seed, episode), env_config.num_nodes, budget=budget,
                           start=(0.0, 0.0), destination=(1.0, 1.0))


def run_episode(task: EvalTask) -> EpisodeResult:
    """Run one method on one instance (picklable entry point for worker processes)."""
    env_config = EnvConfig.from_dict(task.env)
    instance = evaluation_instance(env_config, task.budget, task.episode, task.seed)
    planner = make_planner(task.method, seed=evaluation_seed(task.seed, task.episode))
    kwargs = env_config.env_kwargs()
    kwargs.pop("num_nodes")
    kwargs.pop("budget_range")
    env = LightIntensityEnv.from_instance(
        instance, invalid_action="raise",
        include_pos_encoding=getattr(planner, "uses_pos_encoding", True),
        render_mode="rgb_array" if task.gif_path else None, **kwargs)
    obs, info = env.reset(seed=evaluation_seed(task.seed, task.episode))
    frames = [env.render()] if task.gif_path else []
    planning = 0.0
    env_time = 0.0
    episode_return = 0.0
    start = time.perf_counter()
    planner.reset(obs, env)
    planning += time.perf_counter() - start
    while True:
        start = time.perf_counter()
        action = planner.act(obs)
        planning += time.perf_counter() - start
        start = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        env_time += time.perf_counter() - start
        episode_return += reward
        if task.gif_path:
            frames.append(env.render())
        if terminated or truncated:
            break
    title = f"{task.method}  budget {task.budget:g}  instance {task.episode}"
    if task.picture_path:
        from offripp.eval.plots import plot_episode

        plot_episode(env, task.picture_path, title=title)
    if task.gif_path:
        from offripp.eval.plots import save_gif

        save_gif(frames, task.gif_path)
    return EpisodeResult(
        method=task.method, budget=float(task.budget), episode=task.episode,
        seed=evaluation_seed(task.seed, task.episode), cov_trace=float(info["cov_trace"]),
        rmse=float(info["rmse"]), success=bool(info["success"]), planning_time_s=planning,
        steps=int(info["steps"]), env_time_s=env_time, path_length=float(info["path_length"]),
        remaining_budget=float(info["remaining_budget"]), episode_return=float(episode_return),
        picture=task.picture_path)


def _single_thread_environment() -> dict[str, str | None]:
    """Pin BLAS threads to 1 in worker processes (one task per core; fair timings)."""
    saved = {}
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        saved[name] = os.environ.get(name)
        os.environ[name] = "1"
    return saved


def _restore_environment(saved: dict[str, str | None]) -> None:
    for name, value in saved.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


def make_tasks(config: EvalConfig, out_dir: Path | None) -> list[EvalTask]:
    tasks = []
    env = config.env.to_dict()
    for method in config.methods:
        for budget in config.budgets:
            for episode in range(config.episodes):
                picture = gif = ""
                if out_dir is not None and episode == 0:
                    stem = out_dir / "pictures" / f"{method_slug(method)}_B{budget:g}_ep0"
                    # Not with_suffix: the stem itself may contain dots ("B3.5", "raor-x-2.5").
                    picture = f"{stem}.png" if config.pictures else ""
                    gif = f"{stem}.gif" if config.gif else ""
                tasks.append(EvalTask(method, float(budget), episode, config.seed, env, picture, gif))
    return tasks


def _run_local(tasks: list[EvalTask], workers: int, progress: bool) -> Iterable[EpisodeResult]:
    bar = tqdm(total=len(tasks), desc="evaluate", unit="ep", disable=not progress)
    try:
        if workers == 1:
            for task in tasks:
                yield run_episode(task)
                bar.update()
            return
        saved = _single_thread_environment()
        try:
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
                futures = [pool.submit(run_episode, task) for task in tasks]
                for future in as_completed(futures):
                    yield future.result()
                    bar.update()
        finally:
            _restore_environment(saved)
    finally:
        bar.close()


def _run_ray(tasks: list[EvalTask], address: str, progress: bool) -> Iterable[EpisodeResult]:
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs the optional extra: pip install 'offripp[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, ignore_reinit_error=True,
                 runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}})
    remote = ray.remote(num_cpus=1)(run_episode)
    pending = [remote.remote(task) for task in tasks]
    bar = tqdm(total=len(tasks), desc="evaluate (ray)", unit="ep", disable=not progress)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
            bar.update()
    finally:
        bar.close()


def evaluate(config: EvalConfig, out_dir: str | Path | None = None, ray_address: str | None = None,
             progress: bool = True) -> list[EpisodeResult]:
    """Run ``config`` and return the rows sorted by (method order, budget, episode).

    With ``out_dir``, writes ``config.json``, ``results.csv``, ``summary.md`` and pictures.
    """
    config.validate()
    for method in config.methods:
        validate_method(method)  # fail before any worker starts
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "pictures").mkdir(exist_ok=True)
        config.save(out / "config.json")
    tasks = make_tasks(config, out)
    if ray_address:
        rows = list(_run_ray(tasks, ray_address, progress))
    else:
        workers = config.workers or os.cpu_count() or 1
        rows = list(_run_local(tasks, min(workers, len(tasks)), progress))
    order = {m: i for i, m in enumerate(config.methods)}
    rows.sort(key=lambda r: (order[r.method], r.budget, r.episode))
    if out is not None:
        write_results_csv(rows, out / "results.csv")
        from offripp.eval.tables import summary_markdown

        (out / "summary.md").write_text(summary_markdown(rows, config))
        if config.pictures:
            from offripp.eval.plots import plot_quality_vs_time

            plot_quality_vs_time(rows, out / "quality_vs_time.png",
                                 title="final Tr(P) vs planning time per trajectory")
    return rows


def write_results_csv(rows: list[EpisodeResult], path: Path) -> None:
    """results.csv: the nine contract columns first, then the extra diagnostics."""
    names = [f.name for f in fields(EpisodeResult)]
    columns = RESULT_COLUMNS + [n for n in names if n not in RESULT_COLUMNS]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow(asdict(row))
    tmp.replace(path)


def read_results_csv(path: str | Path) -> list[EpisodeResult]:
    """Load rows written by :func:`write_results_csv`."""
    casts = {f.name: f.type for f in fields(EpisodeResult)}
    rows = []
    with Path(path).open() as handle:
        for record in csv.DictReader(handle):
            values: dict[str, Any] = {}
            for key, raw in record.items():
                kind = casts[key]
                if kind in ("bool", bool):
                    values[key] = raw == "True"
                elif kind in ("int", int):
                    values[key] = int(raw)
                elif kind in ("float", float):
                    values[key] = float(raw)
                else:
                    values[key] = raw
            rows.append(EpisodeResult(**values))
    return rows


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and population std (ddof = 0, as the published anchors)."""
    array = np.asarray(list(values), dtype=np.float64)
    return float(array.mean()), float(array.std())
