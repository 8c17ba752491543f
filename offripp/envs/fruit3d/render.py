"""A 3-D picture of a fruit3d episode: trees, fruits (seen / not yet seen), the flown path.

Drawn on a private :class:`matplotlib.figure.Figure` with the Agg canvas (no pyplot, no
global backend choice), like :mod:`offripp.eval.plots`. Trees are drawn as vertical
segments at the centres of their squares (a voxel scatter of ~6,000 cubes would dominate
the render time).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from offripp.envs.fruit3d.world import GRID_SIZE, TREE_SIDE, VOXEL_SIZE
from offripp.envs.light.render import figure_to_array

FRAME_FIGSIZE = (6.0, 6.0)
FRAME_DPI = 80
# Unit view direction per yaw index (F +y, B -y, L -x, R +x), for the heading arrow.
_HEADINGS = np.array([[0, 1, 0], [0, -1, 0], [-1, 0, 0], [1, 0, 0]], dtype=np.float64)


def render_frame(env: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of ``env``'s current state (480 x 480 at the defaults)."""
    fig = Figure(figsize=FRAME_FIGSIZE, dpi=FRAME_DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    world = env.world
    centres = np.minimum(world.tree_corners + TREE_SIDE / 2, 1.0)
    for (x, y), h in zip(centres, world.tree_heights):
        ax.plot([x, x], [y, y], [0.0, h], color="saddlebrown", linewidth=3, alpha=0.7)
    flat = world.fruit_voxels
    ix, rest = np.divmod(flat, GRID_SIZE * GRID_SIZE)
    iy, iz = np.divmod(rest, GRID_SIZE)
    points = (np.column_stack([ix, iy, iz]) + 0.5) * VOXEL_SIZE
    seen = env.sensor.seen[flat]
    for mask, colour, label in ((~seen, "tab:red", "fruit, not seen"), (seen, "tab:green", "fruit, seen")):
        if mask.any():
            ax.scatter(*points[mask].T, s=6, color=colour, label=label, depthshade=False)
    path = np.array(env.trajectory)[:, :3]
    ax.plot(*path.T, color="tab:blue", linewidth=1.5, label="path")
    shots = env.measurement_poses
    if len(shots):
        ax.scatter(*shots[:, :3].T, s=8, color="tab:blue", marker="x", depthshade=False)
    pose = env.pose
    heading = _HEADINGS[int(pose[3])] * 0.08
    ax.quiver(*pose[:3], *heading, color="black", linewidth=2)
    ax.set(xlim=(0, 1), ylim=(0, 1), zlim=(0, 1), xlabel="x", ylabel="y", zlabel="z")
    ax.set_title(f"budget left {env.remaining_budget:.2f} / {env.total_budget:.2f}, "
                 f"detected {100 * env.detection_rate:.1f} %", fontsize=10)
    ax.legend(loc="upper left", fontsize=7)
    return figure_to_array(fig)
