"""The 2D light-intensity task: field, PRM graph, GP belief, instances and the env."""

from offripp.envs.light.env import LightIntensityEnv
from offripp.envs.light.field import GaussianMixtureField, evaluation_grid
from offripp.envs.light.gp import IncrementalGP, matern15
from offripp.envs.light.graph import UNREACHABLE, PRMGraph
from offripp.envs.light.instance import Instance, InstanceError, evaluation_seed
from offripp.envs.light.measurements import path_measurements, place_measurements

__all__ = [
    "LightIntensityEnv", "GaussianMixtureField", "evaluation_grid", "IncrementalGP", "matern15",
    "UNREACHABLE", "PRMGraph", "Instance", "InstanceError", "evaluation_seed",
    "path_measurements", "place_measurements",
]
