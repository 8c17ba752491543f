"""Evaluation runs: every method on the same seeded instances, one task per episode.

Protocols (``EvalConfig.task``):

* ``light`` (CAtNIPP reference): start (0, 0), destination (1, 1), ``num_nodes`` PRM
  points, a fixed budget, instance ``i`` drawn with :func:`~offripp.envs.light.evaluation_seed`
  and the config's ``env.field_order``. With the default "interleaved" order, seed 0 and 400
  nodes, instance ``i`` is the reference's own test instance ``i + 1`` (seed 1 + 100 (i + 1)),
  roadmap and field, so its published per-instance results pair with ours
  (:mod:`offripp.eval.paired`); "blocked" gives the instances offripp used earlier.
* ``fruit3d``: instance ``i`` at budget B is
  ``make_env(fruit3d).reset(seed=evaluation_seed(seed, i), options={"budget": B})``.
  The reset seed fixes the world (drawn before the budget, which the option skips), so
  instance ``i`` is the same orchard for every method and budget; the graphs after the
  first depend on the moves. Metrics: detection rate over the world's fruit voxels (ours)
  and over the sampled fruit count N (the reference's), the GP trace T as ``cov_trace``,
  the voxel-grid RMSE of the reference as ``rmse``.

Timing, identical for every method and task: ``planning_time_s`` is the wall time spent
inside the planner's ``reset`` and ``act`` calls; ``env_time_s`` is the wall time of
``env.step`` (the real measurements, GP update, area and Tr(P)), reported separately and
never counted as planning. Quality metrics do not depend on the executor: tasks are seeded
per episode, so local processes, a single process and Ray give identical rows apart from
the timings.
"""

from __future__ import annotations

import json
import os
import re
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm.auto import tqdm

from offripp.config import ConfigError, EvalConfig, Fruit3DConfig, LightConfig, task_config
from offripp.envs import make_env
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.envs.light import Instance, LightIntensityEnv, evaluation_seed
from offripp.eval.plots import plot_episode, plot_quality_vs_time, save_gif, save_png
from offripp.parallel import run_tasks
from offripp.eval.paired import paired_rows, write_paired_csv
from offripp.eval.results import EpisodeResult, write_results_csv
from offripp.eval.tables import summary_markdown
from offripp.io import atomic_write_bytes, exclusive_folder
from offripp.planners import Planner, make_planner, validate_method, weights_digests


@dataclass(frozen=True)
class EvalTask:
    """One episode to run; ``env`` is the task's env config as a dict (LightConfig for light,
    Fruit3DConfig for fruit3d)."""

    method: str
    budget: float
    episode: int
    seed: int
    env: dict[str, Any]
    picture_path: str = ""
    gif_path: str = ""
    task: str = "light"


def method_slug(method: str) -> str:
    """A file-name-safe version of a method spec."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", method).strip("-")


def evaluation_instance(env_config: LightConfig, budget: float, episode: int, base_seed: int) -> Instance:
    """The protocol instance ``episode`` at ``budget``."""
    return Instance.sample(evaluation_seed(base_seed, episode), env_config.num_nodes, budget=budget,
                           start=(0.0, 0.0), destination=(1.0, 1.0), field_order=env_config.field_order)


def evaluation_fruit3d_env(config: Fruit3DConfig, budget: float, episode: int, base_seed: int,
                           render_mode: str | None = None) -> tuple[Fruit3DEnv, dict[str, Any], dict[str, Any]]:
    """The fruit3d protocol instance ``episode`` at ``budget``: a fresh env, reset; returns
    (env, obs, info). The world depends on ``episode`` and ``base_seed`` only."""
    env = make_env(config, invalid_action="raise", render_mode=render_mode)
    obs, info = env.reset(seed=evaluation_seed(base_seed, episode), options={"budget": float(budget)})
    return env, obs, info


def run_episode(task: EvalTask) -> EpisodeResult:
    """Run one method on one instance (picklable entry point for worker processes)."""
    seed = evaluation_seed(task.seed, task.episode)
    planner = make_planner(task.method, seed=seed, task=task.task)
    return EPISODE_RUNNERS[task.task](task, planner, seed)


def _run_light_episode(task: EvalTask, planner: Planner, seed: int) -> EpisodeResult:
    env_config = LightConfig.from_dict(task.env)
    instance = evaluation_instance(env_config, task.budget, task.episode, task.seed)
    kwargs = env_config.env_kwargs()
    kwargs.pop("num_nodes")
    kwargs.pop("budget_range")
    env = LightIntensityEnv.from_instance(
        instance, invalid_action="raise",
        include_pos_encoding=getattr(planner, "uses_pos_encoding", True),
        render_mode="rgb_array" if task.gif_path else None, **kwargs)
    obs, info = env.reset(seed=seed)
    info, planning, env_time, episode_return, frames = _play(planner, env, obs, bool(task.gif_path))
    title = f"{task.method}  budget {task.budget:g}  instance {task.episode}"
    if task.picture_path:
        plot_episode(env, task.picture_path, title=title)
    if task.gif_path:
        save_gif(frames, task.gif_path)
    return _episode_result(task, seed, info, planning, env_time, episode_return)


def _run_fruit3d_episode(task: EvalTask, planner: Planner, seed: int) -> EpisodeResult:
    render = bool(task.picture_path or task.gif_path)
    env, obs, _ = evaluation_fruit3d_env(Fruit3DConfig.from_dict(task.env), task.budget, task.episode, task.seed,
                                         render_mode="rgb_array" if render else None)
    info, planning, env_time, episode_return, frames = _play(planner, env, obs, bool(task.gif_path))
    if task.picture_path:
        # The env's own picture: orchard, fruits seen / not seen, the flown path.
        save_png(frames[-1] if frames else env.render(), task.picture_path)
    if task.gif_path:
        save_gif(frames, task.gif_path)
    return _episode_result(
        task, seed, info, planning, env_time, episode_return,
        detection_rate=float(info["detection_rate"]),
        detection_rate_reference=float(info["detection_rate_reference"]),
        fruits_detected=int(info["fruits_detected"]), fruit_voxels=int(info["fruit_voxels"]),
        fruits_sampled=int(info["fruits_sampled"]))


# How one evaluation episode of each task is played and recorded.
EPISODE_RUNNERS: dict[str, Callable[[EvalTask, Planner, int], EpisodeResult]] = {
    "light": _run_light_episode, "fruit3d": _run_fruit3d_episode}

# The quality-vs-planning-time picture of each task: the metric and its labels.
QUALITY_PLOTS: dict[str, dict[str, Any]] = {
    "light": {"title": "final Tr(P) vs planning time per trajectory"},
    "fruit3d": {"metric": "detection_rate", "scale": 100.0, "ylabel": "mean detection rate [% of fruit voxels]",
                "title": "detection rate vs planning time per trajectory"},
}


def _episode_result(task: EvalTask, seed: int, info: dict[str, Any], planning: float, env_time: float,
                    episode_return: float, **task_fields: Any) -> EpisodeResult:
    """The row of a finished episode from its last ``info`` (both tasks' envs report the
    common fields); ``task_fields`` are the task-specific ones."""
    return EpisodeResult(
        method=task.method, budget=float(task.budget), episode=task.episode, seed=seed,
        cov_trace=float(info["cov_trace"]), rmse=float(info["rmse"]), success=bool(info["success"]),
        planning_time_s=planning, steps=int(info["steps"]), env_time_s=env_time,
        path_length=float(info["path_length"]), remaining_budget=float(info["remaining_budget"]),
        episode_return=float(episode_return), picture=task.picture_path, **task_fields)


def _play(planner: Planner, env: Any, obs: dict[str, Any],
          record_frames: bool) -> tuple[dict[str, Any], float, float, float, list[np.ndarray]]:
    """Play one episode from ``obs`` (just reset) to its end; returns (last info, planning
    time, env time, return, frames). Frames (``env.render()`` before the first move and
    after every move) only with ``record_frames``."""
    frames = [env.render()] if record_frames else []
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
        if record_frames:
            frames.append(env.render())
        if terminated or truncated:
            break
    return info, planning, env_time, episode_return, frames


def make_tasks(config: EvalConfig, out_dir: Path | None) -> list[EvalTask]:
    """One task per (method, budget, episode) of ``config``, in the rows' order; with
    ``out_dir``, episode 0 of each method and budget also draws its picture (and GIF) there."""
    tasks = []
    env = task_config(config).to_dict()
    for method in config.methods:
        for budget in config.budgets:
            for episode in range(config.episodes):
                picture = gif = ""
                if out_dir is not None and episode == 0:
                    stem = out_dir / "pictures" / f"{method_slug(method)}_B{budget:g}_ep0"
                    # Not with_suffix: the stem itself may contain dots ("B3.5", "raor-x-2.5").
                    picture = f"{stem}.png" if config.pictures else ""
                    gif = f"{stem}.gif" if config.gif else ""
                tasks.append(EvalTask(method, float(budget), episode, config.seed, env, picture, gif,
                                      config.task))
    return tasks


# Beside an unfinished evaluation's output: a JSON header line (the settings: the config without
# its ``methods`` and ``workers``; and each method's weights digests), then one JSON line per
# finished episode. Episodes are seeded one by one, so a method's rows stay valid when other
# methods are added or removed; they are kept as long as its weights are the same.
PARTIAL_RESULTS = "results.partial.jsonl"


def _partial_header(config: EvalConfig) -> dict[str, Any]:
    settings = config.to_dict()
    settings.pop("workers", None)
    settings.pop("methods", None)
    header = {"settings": settings, "weights": {method: weights_digests(method) for method in config.methods}}
    return json.loads(json.dumps(header))  # JSON form (lists where the config has tuples), as read back


def _read_header(line: str) -> dict[str, Any] | None:
    """A partial file's header; one of an older offripp (the whole config and a list of
    digests in method order) is read into the same form."""
    try:
        header = json.loads(line)
    except ValueError:
        return None
    if not isinstance(header, dict):
        return None
    if "config" in header and isinstance(header.get("weights"), list):
        settings = dict(header["config"])
        methods = settings.pop("methods", [])
        settings.pop("workers", None)
        return {"settings": settings, "weights": dict(zip(methods, header["weights"]))}
    if isinstance(header.get("settings"), dict) and isinstance(header.get("weights"), dict):
        return header
    return None


def _write_partial_header(path: Path, header: dict[str, Any]) -> None:
    atomic_write_bytes(path, (json.dumps(header) + "\n").encode())


def _append_partial(path: Path, row: EpisodeResult) -> None:
    with path.open("a") as handle:
        handle.write(json.dumps(asdict(row)) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def _finished_rows(path: Path, header: dict[str, Any], tasks: list[EvalTask]) -> list[EpisodeResult]:
    """The episodes of ``tasks`` that an interrupted evaluation with the same settings has
    finished with the same weights behind their method (:func:`_partial_header`). Rewrites
    ``path`` for this evaluation: without a torn last line or the rows of a method whose
    weights changed, keeping those of methods this evaluation does not run. Raises
    :class:`~offripp.config.ConfigError` when ``path`` holds episodes of other settings
    rather than discard them."""
    lines = path.read_text().splitlines() if path.exists() else []
    saved = _read_header(lines[0]) if lines else None
    if lines and saved is None:
        raise ConfigError(f"{path}: unreadable header; it is not an offripp evaluation's partial results "
                          "(move it away to start this evaluation)")
    if saved is None:
        _write_partial_header(path, header)
        return []
    if saved["settings"] != header["settings"]:
        changed = sorted(key for key in set(saved["settings"]) | set(header["settings"])
                         if saved["settings"].get(key) != header["settings"].get(key))
        raise ConfigError(f"{path} holds the finished episodes of an interrupted evaluation with other settings "
                          f"(differs in {', '.join(changed)}); finish it with its settings, or use another --out "
                          "(or delete that file to start afresh)")
    stale = sorted(method for method, digests in header["weights"].items()
                   if method in saved["weights"] and digests != saved["weights"][method])
    if stale:
        warnings.warn(f"{path}: the weights of {', '.join(stale)} changed since their episodes were played; "
                      "playing them again", stacklevel=3)
    weights = {method: digests for method, digests in saved["weights"].items() if method not in stale}
    weights.update(header["weights"])
    wanted = {(task.method, task.budget, task.episode) for task in tasks}
    kept, rows = [], []
    for line in lines[1:]:
        try:
            row = EpisodeResult(**json.loads(line))
        except (ValueError, TypeError):
            break  # the line a kill tore: that episode runs again, and so does any after it
        if row.method in stale or row.method not in weights:
            continue
        kept.append(row)
        if (row.method, row.budget, row.episode) in wanted:
            rows.append(row)
    # Rewrite without a torn tail, so that the rows appended next start on a line of their own.
    atomic_write_bytes(path, "".join(json.dumps(item) + "\n" for item in
                                     [{"settings": header["settings"], "weights": weights},
                                      *(asdict(row) for row in kept)]).encode())
    return rows


def evaluate(config: EvalConfig, out_dir: str | Path | None = None, ray_address: str | None = None,
             progress: bool = True) -> list[EpisodeResult]:
    """Run ``config`` and return the rows sorted by (method order, budget, episode).

    With ``out_dir``, writes ``config.json``, ``results.csv``, ``summary.md`` and pictures, and
    ``paired.csv`` when some method has published per-instance results on these instances
    (:mod:`offripp.eval.paired`: ours, theirs, difference and won per instance).

    Resumable: with ``out_dir`` every finished episode is appended to
    ``results.partial.jsonl`` at once, and a later call with the same settings (``workers``
    aside) runs only the episodes still missing, method by method: a method's finished
    episodes count while its weights are the same, also when methods were added or removed.
    Episodes are seeded one by one, so the resumed rows equal an uninterrupted run's apart
    from the timings. The file is removed once every output is written. Raises
    :class:`~offripp.config.ConfigError` when it holds episodes of other settings (rather than
    discard them), :class:`~offripp.io.FolderBusyError` while another process evaluates into
    ``out_dir``.
    """
    config.validate()
    for method in config.methods:
        validate_method(method, config.task)  # fail before any worker starts or a folder is made
    if out_dir is None:
        return _evaluate(config, None, ray_address, progress)
    with exclusive_folder(out_dir, "evaluates into"):
        return _evaluate(config, Path(out_dir), ray_address, progress)


def _evaluate(config: EvalConfig, out: Path | None, ray_address: str | None, progress: bool) -> list[EpisodeResult]:
    if out is not None:
        (out / "pictures").mkdir(exist_ok=True)  # out itself was made by exclusive_folder
        config.save(out / "config.json")
    tasks = make_tasks(config, out)
    partial = None if out is None else out / PARTIAL_RESULTS
    header = None if partial is None else _partial_header(config)  # hashes every method's weights: once
    rows = [] if partial is None else _finished_rows(partial, header, tasks)
    done = {(row.method, row.budget, row.episode) for row in rows}
    todo = [task for task in tasks if (task.method, task.budget, task.episode) not in done]
    with tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc="evaluate", unit="ep",
              disable=not progress) as bar:
        for row in run_tasks(run_episode, [(task,) for task in todo], config.workers, ray_address):
            rows.append(row)
            if partial is not None:
                _append_partial(partial, row)
            bar.update()
    order = {m: i for i, m in enumerate(config.methods)}
    rows.sort(key=lambda r: (order[r.method], r.budget, r.episode))
    if out is not None:
        write_results_csv(rows, out / "results.csv")
        pairs = paired_rows(rows, config)
        if pairs:
            write_paired_csv(pairs, out / "paired.csv")
        else:  # a rerun into the same folder must not leave another run's pairs behind
            (out / "paired.csv").unlink(missing_ok=True)
        atomic_write_bytes(out / "summary.md", summary_markdown(rows, config).encode())
        if config.pictures:
            plot_quality_vs_time(rows, out / "quality_vs_time.png", **QUALITY_PLOTS[config.task])
        partial.unlink(missing_ok=True)  # last: a kill before this resumes from the episodes, not afresh
    return rows
