"""The robot's belief as the planners know an environment, fed by real readings.

:class:`RobotBelief` *is* a :class:`~offripp.envs.light.LightIntensityEnv` (the same
roadmap, GP, high-information area, budget feature, action mask and observation code), so
every planner sees exactly what it saw in simulation, and planners that read the env at
``reset`` (RAOr, CAtNIPP trajectory sampling) read the robot's belief. What differs:

* there is no ground truth: readings come from the robot (:meth:`add_readings`), at
  whatever points it measured, instead of from ``env.field`` along planned edges;
* the robot's position, remaining budget and measurement residual are set from what the
  robot reports (:meth:`set_state`), not advanced by ``step``.

All coordinates here are planner units (the unit square; see :mod:`offripp.deploy.arena`).
"""

from __future__ import annotations

import numpy as np

from offripp.envs.light import Instance, LightIntensityEnv

# The env's loader builds a ground-truth field from the instance; a robot has none. This
# placeholder mixture only satisfies the loader and is dropped right after (self.field = None).
_PLACEHOLDER_MEANS = np.array([[0.5, 0.5]])
_PLACEHOLDER_SIGMAS = np.array([[1.0, 1.0]])


class RobotBelief(LightIntensityEnv):
    """A light-task env state driven by robot readings (planner units).

    Args:
        node_coords: (n, 2) roadmap nodes in planner units, destination 0 and start 1.
        budget: the mission budget in planner units.
        k, sample_length, length_scale, alpha, threshold, beta: as in
            :class:`~offripp.envs.light.LightIntensityEnv`.
        include_pos_encoding: the network planners' positional encoding in observations.
    """

    def __init__(self, node_coords: np.ndarray, budget: float, k: int = 20, sample_length: float = 0.2,
                 length_scale: float = 0.45, alpha: float = 1e-10, threshold: float = 0.4, beta: float = 1.0,
                 include_pos_encoding: bool = True) -> None:
        instance = Instance(node_coords, _PLACEHOLDER_MEANS, _PLACEHOLDER_SIGMAS, budget)
        super().__init__(k=k, instance=instance, sample_length=sample_length, length_scale=length_scale,
                         alpha=alpha, threshold=threshold, beta=beta, invalid_action="raise",
                         include_pos_encoding=include_pos_encoding)
        self.reset(options={"instance": instance})  # InstanceError: destination unreachable, budget too small
        self.field = None

    @property
    def rmse(self) -> float:
        """Not defined on a robot (no ground truth): NaN."""
        return float("nan")

    def add_readings(self, points: np.ndarray, values: np.ndarray) -> None:
        """Condition the GP on (M, 2) ``points`` (planner units) with normalised ``values``,
        and refresh the belief summaries (node mean/std, high-information area, Tr(P))."""
        self.add_measurements(points, values)

    def set_state(self, node: int, remaining_budget: float, residual: float) -> None:
        """Place the robot at roadmap ``node`` with ``remaining_budget`` (planner units) and
        ``residual`` (path length since its last reading, read by route-scoring planners)."""
        if node != self.current_node:
            self.route.append(int(node))
            self.visited.append(int(node))
        self.current_node = int(node)
        self.remaining_budget = max(float(remaining_budget), 0.0)
        self.residual = float(residual)
