"""Figures for the light-intensity task: episode PNGs, GIFs and quality-vs-time curves.

Everything here draws on a private :class:`matplotlib.figure.Figure` attached to a
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`; pyplot and its global state (and
the process-wide backend choice) are never touched, so these functions are safe to call from
worker processes and threads without a display.

* :func:`plot_episode` -- the env's four-panel frame (:mod:`offripp.envs.light.render`)
  saved as a PNG.
* :func:`save_gif` -- frames to an animated GIF (the last frame is held longer).
* :func:`save_png` -- one frame (any env's ``render()``, e.g. fruit3d's) as a PNG.
* :func:`plot_quality_vs_time` -- mean final Tr(P) (or another per-episode metric, e.g.
  fruit3d's detection rate) against mean planning time per (method, budget), log time axis.
* :func:`plot_table_vs_paper` -- a reproduced table's cells beside the paper's, one panel
  per dataset block.
* :func:`plot_dataset` -- an offline dataset's episodes: the behaviour's final trace and
  metric against the budget, and how long and how rewarding its episodes are.
"""

from __future__ import annotations

import math
import textwrap
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from offripp.envs.light.render import episode_figure

__all__ = ["plot_episode", "save_gif", "save_png", "plot_quality_vs_time", "plot_table_vs_paper", "plot_dataset",
           "dataset_figure", "budget_bin_means"]

PNG_DPI = 110


def _output_path(path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def plot_episode(env: Any, path: str | Path, title: str | None = None, dpi: int = PNG_DPI) -> Path:
    """Save the four-panel figure of ``env``'s current state as a PNG (call it at
    the end of an episode); parent directories are created. Returns the path."""
    path = _output_path(path)
    fig = episode_figure(env, title)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: int = 4,
             hold_last_s: float = 2.0) -> Path:
    """Write ``frames`` ((H, W, 3) or (H, W, 4) uint8, all the same size) as a looping GIF.

    Every frame shows for 1 / fps seconds, the last one for ``max(hold_last_s, 1 / fps)``.
    Note that Pillow merges *identical* consecutive frames into one (adding their
    durations), so a GIF can hold fewer frames than were passed if some repeat exactly.
    """
    from PIL import Image

    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    frames = list(frames)
    if not frames:
        raise ValueError("save_gif needs at least one frame")
    shape = None
    images = []
    for i, frame in enumerate(frames):
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] not in (3, 4):
            raise ValueError(f"frame {i} has shape {frame.shape}; expected (H, W, 3) or (H, W, 4)")
        if frame.dtype != np.uint8:
            raise ValueError(f"frame {i} has dtype {frame.dtype}; expected uint8")
        if shape is None:
            shape = frame.shape[:2]
        elif frame.shape[:2] != shape:
            raise ValueError(f"frame {i} is {frame.shape[:2]}, frame 0 is {shape}: GIF frames must align")
        image = Image.fromarray(np.ascontiguousarray(frame[..., :3]), mode="RGB")
        images.append(image.quantize(colors=256, method=Image.Quantize.MEDIANCUT))
    frame_ms = int(round(1000.0 / fps))
    durations = [frame_ms] * (len(images) - 1) + [max(frame_ms, int(round(1000.0 * hold_last_s)))]
    path = _output_path(path)
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:],
                   duration=durations, loop=0, optimize=False, disposal=1)
    return path


def save_png(frame: np.ndarray, path: str | Path) -> Path:
    """Write one (H, W, 3) or (H, W, 4) uint8 frame as a PNG; parent directories are created."""
    from PIL import Image

    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] not in (3, 4) or frame.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3|4) uint8 frame, got {frame.shape} {frame.dtype}")
    path = _output_path(path)
    Image.fromarray(np.ascontiguousarray(frame[..., :3]), mode="RGB").save(path, format="PNG")
    return path


def _field(row: Any, key: str) -> Any:
    return row[key] if isinstance(row, Mapping) else getattr(row, key)


def _save_figure(fig: Figure, path: str | Path, title: str | None = None) -> Path:
    """Lay out ``fig`` (with an optional overall title) and write it as PNG."""
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = _output_path(path)
    fig.savefig(out, format="png")
    return out


def _read_run_log(log_csv: str | Path) -> list[dict[str, str]]:
    """The rows of a training run's ``log.csv``; ValueError if none is logged yet."""
    import csv

    with Path(log_csv).open() as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{log_csv}: no logged rounds yet")
    return rows


def plot_quality_vs_time(rows: Iterable[Any], path: str | Path, title: str | None = None,
                         min_time_s: float = 1e-6, error_bars: bool = True, metric: str = "cov_trace",
                         ylabel: str = "mean final Tr(P)", scale: float = 1.0) -> Path:
    """Mean final Tr(P) (or ``metric`` x ``scale``) vs mean planning time per (method,
    budget); saves a PNG.

    ``rows``: mappings (or objects with attributes) with ``method``, ``budget``,
    ``metric`` and ``planning_time_s``, typically one per evaluation episode. Rows with a
    missing or non-finite metric or time are ignored; times are floored at ``min_time_s``
    for the log axis. Each method is one marker series (joined in budget order by a faint
    line), each point annotated with its budget; ``error_bars`` adds one standard deviation
    of the metric across the group's rows. Returns the path.
    """
    groups: dict[tuple[str, float], list[tuple[float, float]]] = defaultdict(list)
    for row in rows:
        value = _field(row, metric)
        if value is None:
            continue
        trace = float(value) * scale
        seconds = float(_field(row, "planning_time_s"))
        if not (math.isfinite(trace) and math.isfinite(seconds)):
            continue
        groups[(str(_field(row, "method")), float(_field(row, "budget")))].append((trace, seconds))
    if not groups:
        raise ValueError(f"plot_quality_vs_time needs at least one row with finite {metric} and planning_time_s")

    fig = Figure(figsize=(6.4, 4.6), dpi=PNG_DPI)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    methods = sorted({method for method, _ in groups})
    markers = "osD^vP*Xhp<>"
    colors = [f"C{i % 10}" for i in range(len(methods))]
    for m, method in enumerate(methods):
        budgets = sorted(b for name, b in groups if name == method)
        stats = np.array([[np.mean([s for _, s in groups[(method, b)]]),
                           np.mean([t for t, _ in groups[(method, b)]]),
                           np.std([t for t, _ in groups[(method, b)]])] for b in budgets])
        times = np.maximum(stats[:, 0], min_time_s)
        ax.plot(times, stats[:, 1], color=colors[m], lw=0.8, alpha=0.35, zorder=1)
        ax.errorbar(times, stats[:, 1], yerr=stats[:, 2] if error_bars else None, ls="",
                    marker=markers[m % len(markers)], ms=6, color=colors[m],
                    ecolor=to_rgba(colors[m], 0.45), elinewidth=0.8, capsize=2, label=method, zorder=2)
        for x, y, budget in zip(times, stats[:, 1], budgets):
            ax.annotate(f"B={budget:g}", (x, y), xytext=(5, 4), textcoords="offset points",
                        fontsize=7, color=colors[m])
    ax.set_xscale("log")
    ax.margins(x=0.12, y=0.08)
    ax.set_xlabel("mean planning time per episode [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title or "Solution quality vs planning time", fontsize=11)
    ax.grid(True, which="major", alpha=0.3)
    ax.grid(True, which="minor", alpha=0.1)
    ax.legend(fontsize=8, frameon=False)
    return _save_figure(fig, path)


def plot_learning_curve(log_csv: str | Path, path: str | Path, title: str | None = None) -> Path:
    """Learning curve of a training run from its ``log.csv``: the task's quality metric (mean
    final Tr(P) for light; mean detection rate for fruit3d, whose log has that column), mean
    return and the losses against training episodes (one point per logged round)."""
    rows = _read_run_log(log_csv)
    episodes = np.array([float(r["episodes"]) for r in rows])
    quality = (("mean_detection_rate", "detection rate (higher is better)") if "mean_detection_rate" in rows[0]
               else ("mean_final_cov_trace", "final Tr(P) (lower is better)"))
    panels = [quality, ("mean_return", "episode return"),
              ("policy_loss", "policy loss"), ("value_loss", "value loss")]
    panels = [(key, label) for key, label in panels if key in rows[0]]
    fig = Figure(figsize=(3.4 * len(panels), 3.0), dpi=110)
    FigureCanvasAgg(fig)
    for i, (key, label) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        values = np.array([float(r[key]) if r[key] not in ("", "nan") else np.nan for r in rows])
        ax.plot(episodes, values, color="0.75", linewidth=0.8)
        if len(values) >= 5:
            width = max(1, len(values) // 20)
            ax.plot(episodes[width - 1:], _smooth(values, width), color="C0", linewidth=1.5)
        ax.set_xlabel("training episodes")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    return _save_figure(fig, path, title)


def _smooth(values: np.ndarray, width: int) -> np.ndarray:
    return np.convolve(np.nan_to_num(values), np.ones(width) / width, mode="valid")


def plot_run_comparison(logs: dict[str, str | Path], path: str | Path, title: str | None = None) -> Path:
    """Mean final Tr(P) of several PPO runs (their ``log.csv``) against training episodes
    and against wall-clock hours, side by side: which recipe learns more per episode, and
    which per hour of compute. Curves are running means over ~1/20 of each run's rounds."""
    fig = Figure(figsize=(9.0, 3.4), dpi=110)
    FigureCanvasAgg(fig)
    by_episode = fig.add_subplot(1, 2, 1)
    by_hour = fig.add_subplot(1, 2, 2)
    for i, (label, log_csv) in enumerate(logs.items()):
        rows = _read_run_log(log_csv)
        episodes = np.array([float(r["episodes"]) for r in rows])
        hours = np.array([float(r["wall_s"]) for r in rows]) / 3600
        trace = np.array([float(r["mean_final_cov_trace"]) for r in rows])
        width = max(1, len(rows) // 20)
        for ax, x in ((by_episode, episodes), (by_hour, hours)):
            ax.plot(x[width - 1:], _smooth(trace, width), color=f"C{i}", linewidth=1.5, label=label)
    by_episode.set_xlabel("training episodes")
    by_hour.set_xlabel("wall-clock hours")
    for ax in (by_episode, by_hour):
        ax.set_ylabel("mean final Tr(P) of the round")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    by_episode.legend(fontsize=8)
    return _save_figure(fig, path, title)


def plot_datasize(curve: Sequence[tuple[int, float, float]], raor: tuple[float, float], path: str | Path,
                  budget: float = 10.0, error: str = "std over instances") -> Path:
    """Final Tr(P) of OffRIPP against training episodes, RAOr as a horizontal band;
    ``error`` says what the error bars are (for the legend)."""
    fig = Figure(figsize=(5.0, 3.4), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    sizes = np.array([c[0] for c in curve], dtype=float)
    means = np.array([c[1] for c in curve])
    stds = np.array([c[2] for c in curve])
    ax.errorbar(sizes, means, yerr=stds, marker="o", capsize=3, label=f"OffRIPP (bars: {error})")
    ax.axhline(raor[0], color="C3", linestyle="--", label="RAOr")
    ax.axhspan(raor[0] - raor[1], raor[0] + raor[1], color="C3", alpha=0.1)
    ax.set_xscale("log")
    ax.set_xlabel("training episodes")
    ax.set_ylabel(f"final Tr(P) at budget {budget:g}")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save_figure(fig, path)


def _plain_log_y(ax: Any, minor_size: float) -> None:
    """A log y axis whose ticks read 2, 5, 10, 20 rather than 2 x 10^0, all in one size. Every
    minor tick is labelled while the axis spans at most a decade and a half; beyond that
    labels at every minor tick overlap, so only the 2s and 5s of each decade are."""
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda value, _: _minor_log_label(value, ax.get_ylim())))
    ax.tick_params(axis="y", which="both", labelsize=minor_size)


def _minor_log_label(value: float, limits: tuple[float, float]) -> str:
    """The label of a minor log tick at ``value`` on an axis with ``limits``."""
    low, high = sorted(limits)
    if value <= 0 or low <= 0:
        return ""
    if math.log10(high / low) <= 1.5:
        return f"{value:g}"
    leading = round(value / 10 ** math.floor(math.log10(value)))
    return f"{value:g}" if leading in (2, 5) else ""


def plot_frontier(records: Sequence[Mapping[str, Any]], path: str | Path, solver: str = "RAOr") -> Path:
    """The quality-vs-planning-time frontier: one panel per budget, final Tr(P) against the
    planning time per trajectory, both on log axes (the methods' Tr(P) spans two orders of
    magnitude). ``records``: mappings with ``method`` (label), ``budget``, ``planning_time_s``,
    ``cov_trace``, ``cov_trace_std``, ``instances`` and, for the ``solver``'s settings,
    ``iterations`` (its points are joined in order of iterations and labelled with them). Error
    bars are the standard error of the mean (std / sqrt(instances)): the spread over instances
    is in the table. Saves a PNG and returns its path."""
    budgets = sorted({float(r["budget"]) for r in records})
    if not budgets:
        raise ValueError("plot_frontier needs at least one record")
    fig = Figure(figsize=(4.2 * len(budgets), 4.0), dpi=PNG_DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(budgets), squeeze=False)[0]
    others = sorted({str(r["method"]) for r in records if r.get("iterations") is None})
    markers = "osD^vP*Xhp<>"
    for ax, budget in zip(axes, budgets):
        rows = [r for r in records if float(r["budget"]) == budget]
        curve = sorted((r for r in rows if r.get("iterations") is not None), key=lambda r: int(r["iterations"]))
        if curve:
            times = [max(float(r["planning_time_s"]), 1e-6) for r in curve]
            ax.plot(times, [r["cov_trace"] for r in curve], "-", color="0.4", lw=1.2, marker=".", label=solver)
            for r, t in zip(curve, times):
                ax.annotate(str(r["iterations"]), (t, r["cov_trace"]), textcoords="offset points", xytext=(3, 3),
                            fontsize=7, color="0.3")
        for m, method in enumerate(others):
            for r in (r for r in rows if str(r["method"]) == method):
                sem = float(r["cov_trace_std"]) / math.sqrt(max(int(r.get("instances") or 1), 1))
                ax.errorbar(max(float(r["planning_time_s"]), 1e-6), r["cov_trace"], yerr=sem,
                            ls="", marker=markers[m % len(markers)], ms=6, color=f"C{m % 10}", capsize=2,
                            label=method)
        ax.set_xscale("log")
        _plain_log_y(ax, minor_size=7)
        ax.set_xlabel("planning time per trajectory [s] (one core)")
        ax.set_title(f"budget {budget:g}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mean final Tr(P), ± s.e.m. (lower is better)")
    axes[-1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def plot_table_vs_paper(records: Sequence[Mapping[str, Any]], path: str | Path, value: str = "mean_cov_trace",
                        ylabel: str = "mean final Tr(P) (lower is better)", log_y: bool = True) -> Path:
    """Draw :func:`table_vs_paper_figure` of ``records`` and save it as a PNG at ``path``."""
    return _save_figure(table_vs_paper_figure(records, value, ylabel, log_y), path)


def table_vs_paper_figure(records: Sequence[Mapping[str, Any]], value: str = "mean_cov_trace",
                          ylabel: str = "mean final Tr(P) (lower is better)", log_y: bool = True) -> Figure:
    """A reproduced table (``offripp reproduce table1`` / ``table2``) beside the paper's:
    one panel per dataset block in the order of ``records``, one column per model row; at
    each budget ours is a filled circle and the paper's an open diamond, joined by a line, so
    the gap's size and sign read at a glance. ``records``: the table's CSV rows (``dataset``,
    ``model``, ``budget``, ``value`` and ``paper_mean``, either may be empty). Log y by
    default: the failing baseline's Tr(P) is two orders of magnitude above the others'."""
    def number(record: Mapping[str, Any], key: str) -> float | None:
        raw = record.get(key, "")
        return None if raw in ("", None) else float(raw)

    blocks = list(dict.fromkeys(str(r["dataset"]) for r in records))
    if not blocks:
        raise ValueError("plot_table_vs_paper needs at least one record")
    budgets = sorted({float(r["budget"]) for r in records})
    block_models = {block: list(dict.fromkeys(str(r["model"]) for r in records if str(r["dataset"]) == block))
                    for block in blocks}
    # each panel as wide as its rows need: Table II's blocks hold up to six rows, its solver block one
    columns = [len(models) for models in block_models.values()]
    fig = Figure(figsize=(1.5 + 0.95 * sum(columns), 4.6), dpi=PNG_DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(blocks), squeeze=False, sharey=True, gridspec_kw={"width_ratios": columns})[0]
    width = 0.6 / max(len(budgets), 1)
    for ax, block in zip(axes, blocks):
        models = block_models[block]
        for b, budget in enumerate(budgets):
            offset = (b - (len(budgets) - 1) / 2) * width
            for m, model in enumerate(models):
                cell = next((r for r in records if str(r["dataset"]) == block and str(r["model"]) == model
                             and float(r["budget"]) == budget), None)
                if cell is None:
                    continue
                ours, paper = number(cell, value), number(cell, "paper_mean")
                x = m + offset
                if ours is not None and paper is not None:
                    ax.plot([x, x], [ours, paper], "-", color=f"C{b}", lw=1, alpha=0.6)
                if ours is not None:
                    ax.plot(x, ours, "o", color=f"C{b}", ms=5, label=f"ours, B = {budget:g}" if m == 0 else None)
                if paper is not None:
                    ax.plot(x, paper, "D", mfc="none", mec=f"C{b}", ms=5,
                            label=f"paper, B = {budget:g}" if m == 0 else None)
        ax.set_xticks(range(len(models)))
        ax.set_xlim(-0.5, len(models) - 0.5)
        # row names run to 90 characters ("..., deployed sampling (not in the paper)"): wrapped, level
        ax.set_xticklabels([textwrap.fill(model, 16, break_long_words=False) for model in models], fontsize=6)
        ax.set_title(f"{block} dataset" if block != "solver" else "non-learning solvers", fontsize=9)
        if log_y:
            _plain_log_y(ax, minor_size=6)
        ax.grid(True, which="both", axis="y", alpha=0.3)
    axes[0].set_ylabel(ylabel)
    handles, labels = [], []
    for ax in axes:  # the legend of every marker kind, whichever panel drew it first
        for handle, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    # beside the last panel, not over its points
    axes[-1].legend(handles, labels, fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return fig


def budget_bin_means(budget: np.ndarray, values: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """(centres, means) of the finite ``values`` in ``bins`` equal bins spanning the budgets
    (the largest budget falls in the last bin); empty bins are left out. With a single budget
    the one point is (that budget, the mean)."""
    budget, values = np.asarray(budget, dtype=np.float64), np.asarray(values, dtype=np.float64)
    keep = np.isfinite(values) & np.isfinite(budget)
    budget, values = budget[keep], values[keep]
    if budget.size == 0:
        return np.empty(0), np.empty(0)
    low, high = float(budget.min()), float(budget.max())
    if high == low:
        return np.array([low]), np.array([values.mean()])
    edges = np.linspace(low, high, bins + 1)
    which = np.clip(np.digitize(budget, edges[1:-1]), 0, bins - 1)
    counts = np.bincount(which, minlength=bins)
    sums = np.bincount(which, weights=values, minlength=bins)
    used = counts > 0
    return (0.5 * (edges[:-1] + edges[1:]))[used], sums[used] / counts[used]


def _budget_panel(ax: Any, budget: np.ndarray, values: np.ndarray, unfinished: np.ndarray, ylabel: str,
                  unfinished_label: str, log: bool, bins: int) -> None:
    """One value per episode against its budget: the episodes as faint points (unfinished
    ones red), the mean of each budget bin (:func:`budget_bin_means`) as a line. Non-finite
    values are left out, and with ``log`` so are values <= 0 (the axis is logarithmic)."""
    keep = np.isfinite(values) & (values > 0 if log else True)
    budget, values, unfinished = budget[keep], values[keep], unfinished[keep]
    alpha = float(np.clip(20.0 / np.sqrt(max(len(budget), 1)), 0.05, 0.6))  # visible for 100 episodes, a haze for 18,500
    ax.scatter(budget[~unfinished], values[~unfinished], s=3, alpha=alpha, color="C0", linewidths=0, label="episodes")
    if unfinished.any():
        ax.scatter(budget[unfinished], values[unfinished], s=6, alpha=0.6, color="C3", linewidths=0,
                   label=f"{unfinished_label} ({int(unfinished.sum())})")
    centres, means = budget_bin_means(budget, values, bins)
    ax.plot(centres, means, color="k", marker="o", markersize=3, linewidth=1.2, label="mean per budget bin")
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("budget")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")


def dataset_figure(columns: Mapping[str, np.ndarray], metric: str, metric_axis: str, trace_label: str = "Tr(P)",
                   unfinished_label: str = "did not terminate", title: str | None = None, bins: int = 8) -> Figure:
    """The figure of :func:`plot_dataset` (four axes), not yet laid out or saved."""
    budget = np.asarray(columns["budget"], dtype=np.float64)
    if budget.size == 0:
        raise ValueError("the dataset has no episodes yet: nothing to plot")
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    unfinished = ~np.asarray(columns["terminated"], dtype=bool)
    fig = Figure(figsize=(10, 7.5), dpi=PNG_DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    _budget_panel(axes[0, 0], budget, np.asarray(columns["final_cov_trace"], dtype=np.float64), unfinished,
                  f"final {trace_label}", unfinished_label, log=True, bins=bins)
    _budget_panel(axes[0, 1], budget, np.asarray(columns[metric], dtype=np.float64), unfinished,
                  metric_axis, unfinished_label, log=False, bins=bins)
    for ax, key, label in ((axes[1, 0], "length", "decisions per episode"), (axes[1, 1], "return", "return")):
        values = np.asarray(columns[key], dtype=np.float64)
        values = values[np.isfinite(values)]
        if key == "length" and values.size:  # whole decisions: bars on the integers, never a comb of empty bins
            step = max(1, math.ceil((values.max() - values.min() + 1) / 80))
            edges: Any = np.arange(values.min(), values.max() + step + 1, step) - 0.5
        else:
            edges = 40
        ax.hist(values, bins=edges, color="C0", alpha=0.8)
        if values.size:
            ax.axvline(values.mean(), color="k", linewidth=1.2, label=f"mean {values.mean():.3g}")
            ax.legend(fontsize=7)
        ax.set_xlabel(label)
        ax.set_ylabel("episodes")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_dataset(columns: Mapping[str, np.ndarray], path: str | Path, metric: str, metric_axis: str,
                 trace_label: str = "Tr(P)", unfinished_label: str = "did not terminate", title: str | None = None,
                 bins: int = 8) -> Path:
    """Four panels on an offline dataset's episodes (``columns``: the per-episode arrays of
    :func:`offripp.data.reader.episode_columns`), saved as a PNG: the final ``trace_label``
    (log scale) and ``metric`` (axis label ``metric_axis``) against the budget, with the mean
    per budget bin and the episodes that did not terminate (``unfinished_label``) in red, and
    histograms of the episode length (decisions) and return. Non-finite values are left out.
    ValueError for a dataset without episodes or ``bins`` < 1. Returns the PNG's path."""
    return _save_figure(dataset_figure(columns, metric, metric_axis, trace_label, unfinished_label, title, bins),
                        path)
