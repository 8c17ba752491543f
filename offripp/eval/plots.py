"""Figures for the light-intensity task: episode frames, GIFs and quality-vs-time curves.

Everything here draws on a private :class:`matplotlib.figure.Figure` attached to a
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`; pyplot and its global state (and
the process-wide backend choice) are never touched, so these functions are safe to call from
worker processes and threads without a display.

* :func:`render_frame` -- (H, W, 3) uint8 image of an env's current state (the env's
  ``render()`` in ``rgb_array`` mode). Four panels: ground truth, GP mean, GP std and the
  high-information area, each overlaid with the PRM nodes, the route so far, the measurement
  points, the start (node 1), the destination (node 0) and the robot. The image size depends
  only on ``figsize`` and ``dpi``, so frames of one episode always align in a GIF.
* :func:`plot_episode` -- the same figure saved as a PNG.
* :func:`save_gif` -- frames to an animated GIF (the last frame is held longer).
* :func:`save_png` -- one frame (any env's ``render()``, e.g. fruit3d's) as a PNG.
* :func:`plot_quality_vs_time` -- mean final Tr(P) (or another per-episode metric, e.g.
  fruit3d's detection rate) against mean planning time per (method, budget), log time axis.

Grid convention: the 30x30 evaluation grid is x-major (index = 30 i + j with x = axis[i],
y = axis[j]), so ``values.reshape(30, 30)`` is indexed [x, y]; ``imshow`` with
``origin="lower"`` wants [row = y, column = x], hence the transpose in :func:`_grid_image`.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

__all__ = ["render_frame", "episode_figure", "plot_episode", "save_gif", "save_png", "plot_quality_vs_time"]

FRAME_FIGSIZE = (13.5, 3.75)  # inches; with FRAME_DPI = 80 a frame is 1080 x 300 pixels
FRAME_DPI = 80
PNG_DPI = 110

_HIGH_INFO_CMAP = ListedColormap(["#1f2a44", "#e8833a"])
_PATH_STROKE = [patheffects.withStroke(linewidth=3.2, foreground="black")]


def _grid_image(values: np.ndarray) -> np.ndarray:
    """(G*G,) x-major grid values -> (G, G) image indexed [y, x] for origin='lower'."""
    values = np.asarray(values, dtype=np.float64).ravel()
    side = math.isqrt(len(values))
    if side * side != len(values):
        raise ValueError(f"grid of {len(values)} values is not square")
    return values.reshape(side, side).T


def _suptitle(env: Any, title: str | None) -> str:
    parts = [title] if title else []
    total = getattr(env, "total_budget", None)
    budget = f"budget left {env.remaining_budget:.2f}"
    if total is not None:
        budget += f" / {total:.2f}"
    parts += [budget, f"Tr(P) {env.cov_trace:.2f}", f"RMSE {env.rmse:.4f}",
              f"step {getattr(env, 'steps', len(env.route) - 1)}"]
    return "   |   ".join(parts)


def episode_figure(env: Any, title: str | None = None,
                   figsize: tuple[float, float] = FRAME_FIGSIZE, dpi: int = FRAME_DPI) -> Figure:
    """The four-panel figure of ``env``'s current state (a new Agg-backed Figure).

    Reads ``env.field.grid_values``, ``env.grid_mean``, ``env.grid_var``, ``env.high_info``,
    ``env.graph.coords``, ``env.route``, ``env.measurement_points``,
    ``env.remaining_budget``, ``env.total_budget``, ``env.cov_trace`` and ``env.rmse``.
    """
    if getattr(env, "instance", None) is None:
        raise RuntimeError("the environment has no episode to draw; call reset() first")
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    axes, colorbar_axes = _frame_axes(fig)

    panels = [
        ("Ground truth", env.field.grid_values, "viridis"),
        ("GP mean", env.grid_mean, "viridis"),
        ("GP std", np.sqrt(np.maximum(env.grid_var, 0.0)), "magma"),
        ("High-information area", np.asarray(env.high_info, dtype=np.float64), _HIGH_INFO_CMAP),
    ]
    coords = np.asarray(env.graph.coords)
    route = coords[np.asarray(env.route, dtype=np.int64)]
    measured = np.asarray(env.measurement_points).reshape(-1, 2)
    current = coords[int(env.route[-1])]

    for ax, cax, (name, values, cmap) in zip(axes, colorbar_axes, panels):
        # Fixed colour limits (the field is normalised to [0, 1], the prior std is 1) so
        # colours mean the same thing in every frame and every panel.
        image = ax.imshow(_grid_image(values), origin="lower", extent=(0.0, 1.0, 0.0, 1.0),
                          cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest")
        # Line2D markers rather than scatter: same look, noticeably cheaper to build and draw.
        ax.plot(coords[2:, 0], coords[2:, 1], ls="", marker="o", ms=1.7, mfc="white", mec="none",
                alpha=0.35, zorder=2)
        ax.plot(route[:, 0], route[:, 1], color="white", lw=1.6, zorder=3,
                path_effects=_PATH_STROKE, solid_capstyle="round", solid_joinstyle="round")
        if len(measured):
            ax.plot(measured[:, 0], measured[:, 1], ls="", marker="o", ms=3.2, mfc="#ff3b30",
                    mec="white", mew=0.4, zorder=4)
        ax.plot(*coords[1], ls="", marker="^", ms=8.5, mfc="#35d435", mec="black", mew=0.8,
                zorder=5, clip_on=False)
        ax.plot(*coords[0], ls="", marker="*", ms=11.5, mfc="#ffd400", mec="black", mew=0.8,
                zorder=5, clip_on=False)
        ax.plot(*current, ls="", marker="o", ms=7.0, mfc="none", mec="#ff3b30", mew=1.6,
                zorder=6, clip_on=False)
        ax.set_xlim(0.0, 1.0)
        ax.set_ylim(0.0, 1.0)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(name, fontsize=10, pad=4)
        colorbar = fig.colorbar(image, cax=cax)
        colorbar.ax.tick_params(labelsize=7, length=2, pad=1)
        if cmap is _HIGH_INFO_CMAP:
            colorbar.set_ticks([0.25, 0.75], labels=["low", "high"])
        else:
            colorbar.set_ticks([0.0, 0.5, 1.0])

    handles = [
        Line2D([], [], color="white", lw=1.6, path_effects=_PATH_STROKE, label="route"),
        Line2D([], [], ls="", marker="o", ms=4, mfc="#ff3b30", mec="black", mew=0.3, label="measurements"),
        Line2D([], [], ls="", marker="^", ms=7, mfc="#35d435", mec="black", label="start (node 1)"),
        Line2D([], [], ls="", marker="*", ms=10, mfc="#ffd400", mec="black", label="destination (node 0)"),
        Line2D([], [], ls="", marker="o", ms=6, mfc="none", mec="#ff3b30", mew=1.6, label="robot"),
        Line2D([], [], ls="", marker="o", ms=3, mfc="0.55", mec="none", label="PRM nodes"),
    ]
    fig.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 0.0), ncol=len(handles),
               fontsize=8, frameon=False, handlelength=1.8, columnspacing=2.0, borderaxespad=0.2)
    fig.suptitle(_suptitle(env, title), fontsize=11, y=1.0 - 0.06 / figsize[1], va="top")
    return fig


def _frame_axes(fig: Figure) -> tuple[list[Any], list[Any]]:
    """Four equal square panels, each with a thin colour-bar axis, at fixed positions (in
    inches, scaled to the figure): no tight/constrained layout, which is slower and could
    shift the panels between frames as the numbers in the titles change."""
    width, height = fig.get_size_inches()
    legend_row, title_rows = 0.34, 0.62  # legend below the panels, panel titles + suptitle above
    bar_gap, bar_width, bar_labels, min_spacing = 0.10, 0.11, 0.34, 0.22
    extras = bar_gap + bar_width + bar_labels
    side = min(height - legend_row - title_rows, width / 4 - extras - min_spacing)
    if side <= 0:
        raise ValueError(f"figure size {width:g} x {height:g} in is too small for the frame layout")
    bottom = legend_row + (height - legend_row - title_rows - side) / 2
    unit = side + extras
    spacing = (width - 4 * unit) / 4
    axes, bars = [], []
    for k in range(4):
        x0 = spacing / 2 + k * (unit + spacing)
        axes.append(fig.add_axes((x0 / width, bottom / height, side / width, side / height)))
        bars.append(fig.add_axes(((x0 + side + bar_gap) / width, bottom / height,
                                  bar_width / width, side / height)))
    return axes, bars


def _figure_to_array(fig: Figure) -> np.ndarray:
    canvas = fig.canvas
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., :3])


def render_frame(env: Any, title: str | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of ``env``'s current state (1080 x 300 at the defaults).

    The size is fixed (``FRAME_FIGSIZE`` x ``FRAME_DPI``), independent of the env's state.
    """
    fig = episode_figure(env, title)
    return _figure_to_array(fig)


def _output_path(path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def plot_episode(env: Any, path: str | Path, title: str | None = None, dpi: int = PNG_DPI) -> Path:
    """Save the :func:`render_frame` figure of ``env``'s current state as a PNG (call it at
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
