"""The picture of a mission: the GP belief (mean and std) over the arena with the reported
path and the current waypoint. Used by the ROS node (``~picture``); the same drawing as
``offripp serve``'s ``belief.png``. matplotlib only (Agg canvas, no pyplot state)."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from offripp.deploy.online import OnlinePlanner
from offripp.envs.light.render import grid_image


def mission_png(online: OnlinePlanner, waypoint: tuple[float, float], title: str = "") -> bytes:
    """PNG of the GP mean and std over the arena (metres) with the reported path (white),
    the roadmap route the robot was snapped to (dots) and the waypoint (red star)."""
    belief, arena = online.belief, online.arena
    extent = (arena.xmin, arena.xmax, arena.ymin, arena.ymax)
    path = np.asarray(online.reported_path)
    route = online.node_positions()[np.asarray(online.route, dtype=np.int64)]
    figure = Figure(figsize=(8, 4.0), dpi=90)
    FigureCanvasAgg(figure)
    for axis, values, name in zip(figure.subplots(1, 2), (belief.grid_mean, np.sqrt(np.maximum(belief.grid_var, 0.0))),
                                  ("GP mean (normalised)", "GP std")):
        image = axis.imshow(grid_image(values), origin="lower", extent=extent, cmap="viridis")
        figure.colorbar(image, ax=axis, fraction=0.046)
        axis.plot(path[:, 0], path[:, 1], "w-", lw=1.5)
        axis.plot(route[:, 0], route[:, 1], "wo", ms=2.5)
        axis.plot(*waypoint, "r*", ms=12)
        axis.set_title(name)
        axis.set_xlabel("x (m)")
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


__all__ = ["mission_png"]
