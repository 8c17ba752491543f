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
import re
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm.auto import tqdm

from offripp.config import EnvConfig, EvalConfig
from offripp.envs.light import Instance, LightIntensityEnv, evaluation_seed
from offripp.parallel import run_tasks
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
    rows = []
    with tqdm(total=len(tasks), desc="evaluate", unit="ep", disable=not progress) as bar:
        for row in run_tasks(run_episode, [(task,) for task in tasks], config.workers, ray_address):
            rows.append(row)
            bar.update()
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
