"""Pictures of a light-intensity episode: the env's ``render()`` frame.

Everything here draws on a private :class:`matplotlib.figure.Figure` attached to a
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`; pyplot and its global state (and
the process-wide backend choice) are never touched, so these functions are safe to call from
worker processes and threads without a display.

:func:`render_frame` is the (H, W, 3) uint8 image of an env's current state (the env's
``render()`` in ``rgb_array`` mode). Four panels: ground truth, GP mean, GP std and the
high-information area, each overlaid with the PRM nodes, the route so far, the measurement
points, the start (node 1), the destination (node 0) and the robot. The image size depends
only on ``figsize`` and ``dpi``, so frames of one episode always align in a GIF.
:func:`episode_figure` is the same picture as a Figure (``offripp.eval.plots.plot_episode``
saves it as a PNG).

Grid convention: the 30x30 evaluation grid is x-major (index = 30 i + j with x = axis[i],
y = axis[j]), so ``values.reshape(30, 30)`` is indexed [x, y]; ``imshow`` with
``origin="lower"`` wants [row = y, column = x], hence the transpose in :func:`grid_image`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from matplotlib import patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

__all__ = ["render_frame", "episode_figure", "figure_to_array", "grid_image"]

FRAME_FIGSIZE = (13.5, 3.75)  # inches; with FRAME_DPI = 80 a frame is 1080 x 300 pixels
FRAME_DPI = 80
PNG_DPI = 110

_HIGH_INFO_CMAP = ListedColormap(["#1f2a44", "#e8833a"])
_PATH_STROKE = [patheffects.withStroke(linewidth=3.2, foreground="black")]


def grid_image(values: np.ndarray) -> np.ndarray:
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
        image = ax.imshow(grid_image(values), origin="lower", extent=(0.0, 1.0, 0.0, 1.0),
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


def figure_to_array(fig: Figure) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of a drawn Agg figure."""
    canvas = fig.canvas
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., :3])


def render_frame(env: Any, title: str | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of ``env``'s current state (1080 x 300 at the defaults).

    The size is fixed (``FRAME_FIGSIZE`` x ``FRAME_DPI``), independent of the env's state.
    """
    fig = episode_figure(env, title)
    return figure_to_array(fig)
