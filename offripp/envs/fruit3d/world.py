"""The orchard of the 3D fruit-identification task: trees, fruits and their voxel grid.

The workspace is the unit cube [0, 1)^3 cut into a 50 x 50 x 50 voxel grid (edge 0.02); a
continuous coordinate c falls in voxel ``floor(50 c)`` on each axis. Voxel values: 0 free,
1 tree, 2 fruit (a fruit overwrites a tree voxel). The grid is stored here as
``grid[ix, iy, iz]`` (the reference stores [z][x][y]; only the storage order differs).

Sampling rules (docs/design/fruit3d-reference.md §1), quirks included on purpose:

* Always 25 trees. A tree is an axis-aligned square footprint of side 0.06 whose
  **lower-left corner** is the tree's anchor point, snapped to the lattice of pitch
  0.99 / 50 = 0.0198 (not the voxel lattice). Squares can reach past 1.0; the part outside
  the cube is lost. Footprints may overlap.
* Tree voxels: every (x, y) column whose cell centre lies strictly inside the square, for
  z-indices 0 .. floor(50 h) - 1, with height h ~ U[0.2, 0.99).
* ``"random"`` anchors: 25 uniform points in [0, 1)^2; for every ordered pair i != j the
  point i is redrawn while it lies closer than 1.414 * 3 / 50 to point j. The check is not
  exhaustive (a redrawn point is not re-tested against the j already passed), so spacing
  is not guaranteed. ``"grid"`` anchors: {0.1, 0.3, 0.5, 0.7, 0.9}^2.
* Fruits: N ~ integer U[200, 249]; tree weights w ~ U(0, 1) normalised; tree i gets
  floor(w_i N) fruits (so fewer than N are placed). A fruit's (x, y) is uniform on the
  part of its tree's square inside the unit square, z ~ U[0, h_i). Several fruits can share
  a voxel, fruits can sit in columns next to the trunk and one voxel above its top.

The reference finds a fruit's (x, y) by rejection sampling over the whole unit square; we
draw it directly from the clipped square, which is the same uniform distribution (the
reference's RNG stream cannot be reproduced anyway) without ~280 rejected draws per fruit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRID_SIZE = 50
VOXEL_SIZE = 1.0 / GRID_SIZE
NUM_TREES = 25
TREE_SIDE = 3 * VOXEL_SIZE  # 0.06
SNAP_PITCH = 0.99 / GRID_SIZE  # 0.0198
MIN_TREE_SPACING = 1.414 * 3 / GRID_SIZE  # ~0.0849
HEIGHT_RANGE = (0.2, 0.99)  # U[0.2, 1.0 * h_max_ratio)
FRUIT_COUNT_RANGE = (200, 250)  # integers, upper bound exclusive
GRID_ANCHORS = (0.1, 0.3, 0.5, 0.7, 0.9)
LAYOUTS = ("random", "grid")

FREE, TREE, FRUIT = 0, 1, 2


def voxel_index(points: np.ndarray) -> np.ndarray:
    """(..., 3) continuous points -> (..., 3) int64 voxel indices, ``floor(50 c)`` clipped
    to the grid (a coordinate that rounds to 1.0 stays in the last voxel)."""
    return np.clip(np.floor(np.asarray(points, dtype=np.float64) * GRID_SIZE), 0, GRID_SIZE - 1).astype(np.int64)


def flat_index(voxels: np.ndarray) -> np.ndarray:
    """(..., 3) voxel indices [ix, iy, iz] -> flat indices into ``grid.ravel()``."""
    voxels = np.asarray(voxels, dtype=np.int64)
    return (voxels[..., 0] * GRID_SIZE + voxels[..., 1]) * GRID_SIZE + voxels[..., 2]


def snap(points: np.ndarray) -> np.ndarray:
    """Snap anchor points to the 0.0198 lattice: ``floor(p * 50 / 0.99) * 0.99 / 50``."""
    return np.floor(np.asarray(points, dtype=np.float64) * GRID_SIZE / 0.99) * 0.99 / GRID_SIZE


def spaced_random_anchors(rng: np.random.Generator, count: int = NUM_TREES,
                          min_spacing: float = MIN_TREE_SPACING) -> np.ndarray:
    """(count, 2) uniform points with the reference's non-exhaustive spacing redraw."""
    points = rng.random((count, 2))
    for i in range(count):
        for j in range(count):
            if i == j:
                continue
            # Only the pair (i, j) is re-tested: a redraw can bring point i close to an
            # earlier j again. That is the reference behaviour (spec §1, §9.16).
            while np.hypot(*(points[i] - points[j])) < min_spacing:
                points[i] = rng.random(2)
    return points


def tree_columns(corner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Voxel columns (ix, iy) of a square footprint: those whose cell centre lies strictly
    inside the open square (corner, corner + 0.06) on both axes (clipped to the grid)."""
    centres = (np.arange(GRID_SIZE) + 0.5) * VOXEL_SIZE
    inside_x = np.flatnonzero((centres > corner[0]) & (centres < corner[0] + TREE_SIDE))
    inside_y = np.flatnonzero((centres > corner[1]) & (centres < corner[1] + TREE_SIDE))
    ix, iy = np.meshgrid(inside_x, inside_y, indexing="ij")
    return ix.ravel(), iy.ravel()


# eq=False: the fields are arrays (element-wise ==); worlds compare by identity.
@dataclass(frozen=True, eq=False)
class FruitWorld:
    """A ground-truth orchard. Build one with :meth:`sample` or :meth:`build`.

    Attributes:
        tree_corners: (n_trees, 2) lower-left corners of the tree squares.
        tree_heights: (n_trees,) tree heights.
        fruit_positions: (n_fruits, 3) continuous fruit positions.
        num_sampled: the sampled fruit count N (>= fruits placed), the reference's
            detection-rate denominator.
        layout: how it was made ("random", "grid" or "custom").
        grid: (50, 50, 50) uint8 voxel values, indexed [ix, iy, iz] (read-only).
        fruit_voxels: sorted distinct flat indices of the fruit voxels (read-only).
    """

    tree_corners: np.ndarray
    tree_heights: np.ndarray
    fruit_positions: np.ndarray
    num_sampled: int
    layout: str = "custom"
    grid: np.ndarray = field(init=False, repr=False)
    fruit_voxels: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        corners = np.asarray(self.tree_corners, dtype=np.float64).reshape(-1, 2)
        heights = np.asarray(self.tree_heights, dtype=np.float64).reshape(-1)
        fruits = np.asarray(self.fruit_positions, dtype=np.float64).reshape(-1, 3)
        if len(corners) != len(heights):
            raise ValueError(f"{len(corners)} tree corners but {len(heights)} tree heights")
        if np.any(heights < 0) or np.any(heights > 1):
            raise ValueError("tree heights must lie in [0, 1]")
        if len(fruits) == 0:
            raise ValueError("a world needs at least one fruit (the utility is normalised by the fruit voxels)")
        if np.any(fruits < 0) or np.any(fruits >= 1):
            raise ValueError("fruit positions must lie in the unit cube [0, 1)^3")
        if self.num_sampled < 1:
            raise ValueError(f"num_sampled must be >= 1, got {self.num_sampled}")
        grid = np.zeros((GRID_SIZE,) * 3, dtype=np.uint8)
        for corner, height in zip(corners, heights):
            ix, iy = tree_columns(corner)
            grid[ix, iy, : int(np.floor(GRID_SIZE * height))] = TREE
        fruit_vox = voxel_index(fruits)
        grid[fruit_vox[:, 0], fruit_vox[:, 1], fruit_vox[:, 2]] = FRUIT
        fruit_flat = np.unique(flat_index(fruit_vox))
        for name, value in (("tree_corners", corners), ("tree_heights", heights),
                            ("fruit_positions", fruits), ("grid", grid), ("fruit_voxels", fruit_flat)):
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        object.__setattr__(self, "num_sampled", int(self.num_sampled))

    @classmethod
    def build(cls, tree_corners: np.ndarray, tree_heights: np.ndarray, fruit_positions: np.ndarray,
              num_sampled: int | None = None) -> FruitWorld:
        """A hand-made world; ``num_sampled`` defaults to the number of fruits given."""
        fruits = np.asarray(fruit_positions, dtype=np.float64).reshape(-1, 3)
        return cls(tree_corners, tree_heights, fruits, len(fruits) if num_sampled is None else num_sampled)

    @classmethod
    def sample(cls, rng: np.random.Generator, layout: str = "random") -> FruitWorld:
        """Draw a world from ``rng`` with the reference's rules (module docstring)."""
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if layout == "random":
            anchors = spaced_random_anchors(rng)
        else:
            gx, gy = np.meshgrid(GRID_ANCHORS, GRID_ANCHORS, indexing="ij")
            anchors = np.stack([gx.ravel(), gy.ravel()], axis=1)
        corners = snap(anchors)
        heights = rng.uniform(*HEIGHT_RANGE, size=NUM_TREES)
        num_sampled = int(rng.integers(*FRUIT_COUNT_RANGE))
        weights = rng.random(NUM_TREES)
        counts = np.floor(weights / weights.sum() * num_sampled).astype(np.int64)
        owner = np.repeat(np.arange(NUM_TREES), counts)
        low = corners[owner]
        high = np.minimum(low + TREE_SIDE, 1.0)
        xy = low + rng.random((len(owner), 2)) * (high - low)
        z = rng.random(len(owner)) * heights[owner]
        fruits = np.column_stack([xy, z])
        # Rounding of low + u (high - low) can reach exactly 1.0; keep the point in the cube.
        fruits = np.minimum(fruits, np.nextafter(1.0, 0.0))
        return cls(corners, heights, fruits, num_sampled, layout)

    @property
    def num_fruits(self) -> int:
        """Fruits placed (below ``num_sampled`` because of the flooring)."""
        return len(self.fruit_positions)

    @property
    def num_fruit_voxels(self) -> int:
        """Distinct voxels holding a fruit (the detection-rate denominator we use)."""
        return len(self.fruit_voxels)

    @property
    def num_tree_voxels(self) -> int:
        return int(np.count_nonzero(self.grid == TREE))
