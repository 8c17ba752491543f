"""The fruit3d environment as it was before its speed-up, kept as the reference.

:class:`ReferenceFruit3DEnv` is :class:`~offripp.envs.fruit3d.Fruit3DEnv` with the parts
that were made faster put back as they were written first, on purpose without any of the
shortcuts:

* belief: :class:`ReferenceUtilityBelief`, the general
  :class:`~offripp.envs.light.gp.IncrementalGP` on the materialised 500,000-pose lattice
  (four (M, T) coordinate differences per kernel row, fresh (m, T) buffers at every reset,
  fresh arrays for every product and summary);
* camera: :class:`ReferenceFruitSensor`, the view clipped from (3836, 3) voxel triples
  per shot;
* ``rmse``: recomputed from the whole 50^3 grids on every ``info``.

Both envs do the same floating-point operations in the same order, so observations,
rewards, detections and ``info`` are bit-identical (``tests/test_fruit3d_reference.py``
checks many seeds and steps); ``offripp bench fruit3d`` times one against the other.
"""

from __future__ import annotations

import numpy as np

from offripp.envs.fruit3d.belief import ALPHA, BETA, LENGTH_SCALE, THRESHOLD, pose_lattice
from offripp.envs.fruit3d.env import Fruit3DEnv
from offripp.envs.fruit3d.sensor import FruitSensor, visible_voxels
from offripp.envs.fruit3d.world import FruitWorld, flat_index
from offripp.envs.light.gp import IncrementalGP

__all__ = ["ReferenceUtilityBelief", "ReferenceFruitSensor", "ReferenceFruit3DEnv"]


class ReferenceUtilityBelief:
    """The GP over poses on the general incremental GP (the first implementation).

    Same interface and results as :class:`~offripp.envs.fruit3d.belief.UtilityBelief`.
    """

    def __init__(self, lattice_size: int = 50, length_scale: float = LENGTH_SCALE, alpha: float = ALPHA,
                 threshold: float = THRESHOLD, beta: float = BETA,
                 dtype: type | np.dtype = np.float32) -> None:
        self.lattice = pose_lattice(lattice_size)
        self.lattice_size = int(lattice_size)
        self.threshold = float(threshold)
        self.beta = float(beta)
        self.gp = IncrementalGP(self.lattice, length_scale, alpha, dtype=dtype)
        self.initial_trace = float(len(self.lattice))
        self.reset()

    def reset(self) -> None:
        self.gp.reset()
        self.skipped_duplicates = 0
        self._summarise()

    @property
    def count(self) -> int:
        return self.gp.count

    def add(self, poses: np.ndarray, utilities: np.ndarray) -> int:
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
        utilities = np.asarray(utilities, dtype=np.float64).reshape(-1)
        added = 0
        for pose, utility in zip(poses, utilities):
            if self.gp.count and np.any(np.all(self.gp.points == pose, axis=1)):
                self.skipped_duplicates += 1
                continue
            self.gp.add(pose[None, :], np.array([utility]))
            added += 1
        if added:
            self._summarise()
        return added

    def _summarise(self) -> None:
        variance = self.gp.variance
        std = np.sqrt(variance)
        self.high_info = self.gp.mean + self.beta * std >= self.threshold
        self.trace = float(variance[self.high_info].sum(dtype=np.float64))

    @property
    def high_info_count(self) -> int:
        return int(np.count_nonzero(self.high_info))

    def predict(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean, variance = self.gp.predict(poses)
        return mean, np.sqrt(variance)


class ReferenceFruitSensor(FruitSensor):
    """The camera with the first implementation of the view."""

    def visible(self, point: np.ndarray, yaw: int) -> np.ndarray:
        return flat_index(visible_voxels(point, yaw, self.min_index))


class ReferenceFruit3DEnv(Fruit3DEnv):
    """:class:`~offripp.envs.fruit3d.Fruit3DEnv` on the reference belief and camera
    (module docstring); the same arguments."""

    def _make_belief(self, lattice_size: int, length_scale: float, alpha: float, threshold: float,
                     beta: float, dtype: np.dtype) -> ReferenceUtilityBelief:
        return ReferenceUtilityBelief(lattice_size, length_scale, alpha, threshold, beta, dtype=dtype)

    def _make_sensor(self, world: FruitWorld) -> ReferenceFruitSensor:
        return ReferenceFruitSensor(world)

    @property
    def rmse(self) -> float:
        diff = self.world.grid.astype(np.float64) - self.sensor.belief
        return float(np.sqrt(np.mean(diff * diff)))
