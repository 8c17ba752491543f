"""The 3D fruit-identification task: orchard world, camera, action graph, GP belief, env."""

from offripp.envs.fruit3d.belief import UtilityBelief, pose_lattice
from offripp.envs.fruit3d.env import Fruit3DEnv
from offripp.envs.fruit3d.graph import NUM_ACTION_NODES, ActionGraph, sample_shell
from offripp.envs.fruit3d.sensor import FruitSensor, Measurement, half_width, view_offsets, visible_voxels
from offripp.envs.fruit3d.world import FruitWorld, flat_index, voxel_index

__all__ = [
    "Fruit3DEnv", "FruitWorld", "FruitSensor", "Measurement", "ActionGraph", "UtilityBelief",
    "NUM_ACTION_NODES", "half_width", "view_offsets", "visible_voxels",
    "sample_shell", "pose_lattice", "flat_index", "voxel_index",
]
