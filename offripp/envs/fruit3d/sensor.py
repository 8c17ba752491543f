"""The camera of the 3D fruit task: an axis-aligned pyramid of voxels (docs/design/fruit3d-reference.md §3).

The camera sits in voxel ``floor(50 p)`` of its position p and looks along one of four
horizontal directions (the yaw index): 0 = +y, 1 = -y, 2 = -x, 3 = +x. It never pitches.

Shape, built as the reference builds it: the union over d = 0 .. DEPTH - 1 of the boxes
with forward offsets [floor(2d / 3), d] and sideways / vertical offsets [-d, d]. At forward
offset f that gives a square cross-section of half-width w(f) = min(11, floor((3f + 2) / 2))
(1, 2, 4, 5, 7, 8, 10, 11, 11, 11, 11, 11), 3,836 voxels in all, the camera voxel included.
For the negative facings (yaw 1 and 2) the same shape is moved one voxel back: backward
offsets 1 .. 12, camera voxel excluded.

Kept from the reference on purpose (spec §9.5): no occlusion (everything inside the volume
is seen, behind trees too), no noise. Fixed (§9.4): voxels are visible on indices 0 .. 49;
the reference keeps only 1 .. 49, which ``min_index=1`` reproduces.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from offripp.envs.fruit3d.world import FRUIT, GRID_SIZE, TREE, FruitWorld, voxel_index

DEPTH = 12
NUM_YAWS = 4
YAW_NAMES = ("F", "B", "L", "R")  # +y, -y, -x, +x
# (axis the camera looks along, sign) per yaw index.
YAW_DIRECTIONS = ((1, +1), (1, -1), (0, -1), (0, +1))


def half_width(forward: int) -> int:
    """Closed-form half-width w(f) of the cross-section at forward offset f (0-based)."""
    return min(DEPTH - 1, (3 * forward + 2) // 2)


@cache
def _forward_shape() -> np.ndarray:
    """(V, 3) [forward, sideways, vertical] offsets of the +facing pyramid, from the
    reference's union-of-boxes construction (a set, so overlaps count once)."""
    cells: set[tuple[int, int, int]] = set()
    for d in range(DEPTH):
        for f in range((2 * d) // 3, d + 1):
            for s in range(-d, d + 1):
                for v in range(-d, d + 1):
                    cells.add((f, s, v))
    shape = np.array(sorted(cells), dtype=np.int64)
    shape.flags.writeable = False
    return shape


@cache
def view_offsets(yaw: int) -> np.ndarray:
    """(3836, 3) voxel offsets [dx, dy, dz] seen from the camera voxel with this yaw."""
    if yaw not in range(NUM_YAWS):
        raise ValueError(f"yaw must be one of 0..3, got {yaw!r}")
    shape = _forward_shape()
    forward, sideways, vertical = shape[:, 0], shape[:, 1], shape[:, 2]
    axis, sign = YAW_DIRECTIONS[yaw]
    # Negative facings: the shape moved one voxel back (offsets -1 .. -12).
    along = forward if sign > 0 else -(forward + 1)
    offsets = np.empty_like(shape)
    offsets[:, axis] = along
    offsets[:, 1 - axis] = sideways
    offsets[:, 2] = vertical
    offsets.flags.writeable = False
    return offsets


@cache
def _view_columns(yaw: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The offsets of :func:`view_offsets` per axis (dx, dy, dz) and as flat-index offsets."""
    offsets = view_offsets(yaw)
    columns = tuple(np.ascontiguousarray(offsets[:, c]) for c in range(3))
    flat = (columns[0] * GRID_SIZE + columns[1]) * GRID_SIZE + columns[2]
    for array in (*columns, flat):
        array.flags.writeable = False
    return (*columns, flat)


def visible_flat(point: np.ndarray, yaw: int, min_index: int = 0) -> np.ndarray:
    """Flat indices of :func:`visible_voxels`, in the same order: the camera voxel's flat
    index plus the per-yaw flat offsets, clipped axis by axis (no (3836, 3) temporaries)."""
    vx, vy, vz = (int(v) for v in voxel_index(point))
    dx, dy, dz, flat = _view_columns(int(yaw))
    inside = (dx >= min_index - vx) & (dx < GRID_SIZE - vx)
    inside &= (dy >= min_index - vy) & (dy < GRID_SIZE - vy)
    inside &= (dz >= min_index - vz) & (dz < GRID_SIZE - vz)
    return flat[inside] + ((vx * GRID_SIZE + vy) * GRID_SIZE + vz)


def visible_voxels(point: np.ndarray, yaw: int, min_index: int = 0) -> np.ndarray:
    """(K, 3) voxel indices inside the view from continuous ``point`` with ``yaw``,
    clipped to indices ``min_index`` .. 49 on every axis."""
    voxels = voxel_index(point)[None, :] + view_offsets(int(yaw))
    inside = np.all((voxels >= min_index) & (voxels < GRID_SIZE), axis=1)
    return voxels[inside]


@dataclass(frozen=True)
class Measurement:
    """What one camera shot returns.

    Attributes:
        fruit_voxels: flat indices of the fruit voxels in view.
        tree_voxels: flat indices of the tree voxels in view.
        new_fruit_voxels: how many of ``fruit_voxels`` had not been seen before this shot.
    """

    fruit_voxels: np.ndarray
    tree_voxels: np.ndarray
    new_fruit_voxels: int

    @property
    def fruit_count(self) -> int:
        """Fruit voxels in view, already seen ones included (the reference's utility)."""
        return len(self.fruit_voxels)


class FruitSensor:
    """The camera over one ground-truth world, with the episode's record of what it saw.

    Args:
        world: the ground truth it observes.
        min_index: smallest visible voxel index on each axis (0; the reference uses 1).

    Attributes:
        seen: (125000,) bool, voxels that were inside at least one view since ``reset``.
        belief: (50, 50, 50) uint8, observed tree (1) and fruit (2) voxels; free space is
            never marked (reference rule).
        fruit_voxels_seen, tree_voxels_seen: distinct fruit / tree voxels seen since ``reset``.
    """

    def __init__(self, world: FruitWorld, min_index: int = 0) -> None:
        if min_index not in (0, 1):
            raise ValueError(f"min_index must be 0 or 1, got {min_index!r}")
        self.world = world
        self.min_index = int(min_index)
        self._truth = world.grid.ravel()
        self._tree_voxels = world.num_tree_voxels
        self.reset()

    def reset(self) -> None:
        """Forget everything seen (start of an episode, spec §9.14)."""
        self.seen = np.zeros(GRID_SIZE**3, dtype=bool)
        self.belief = np.zeros((GRID_SIZE,) * 3, dtype=np.uint8)
        self.fruit_voxels_seen = 0
        self.tree_voxels_seen = 0

    def visible(self, point: np.ndarray, yaw: int) -> np.ndarray:
        """Flat indices of the voxels in view from ``point`` with ``yaw``."""
        return visible_flat(point, yaw, self.min_index)

    def measure(self, point: np.ndarray, yaw: int) -> Measurement:
        """Take one shot: report the trees and fruits in view and record them as seen."""
        flat = self.visible(point, yaw)
        values = self._truth[flat]
        fruits = flat[values == FRUIT]
        trees = flat[values == TREE]
        new = int(np.count_nonzero(~self.seen[fruits]))
        self.tree_voxels_seen += int(np.count_nonzero(~self.seen[trees]))
        self.seen[flat] = True
        belief = self.belief.reshape(-1)
        belief[fruits] = FRUIT
        belief[trees] = TREE
        self.fruit_voxels_seen += new
        return Measurement(fruits, trees, new)

    @property
    def squared_error(self) -> int:
        """Sum over the grid of (true value - observed value)^2: only unseen tree and fruit
        voxels differ (the observed grid holds the true value once seen), so it is a count."""
        return (FRUIT**2 * (self.world.num_fruit_voxels - self.fruit_voxels_seen)
                + TREE**2 * (self._tree_voxels - self.tree_voxels_seen))
