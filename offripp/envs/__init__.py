"""Environments. Importing this module registers them with Gymnasium.

``gymnasium.make("offripp/LightIntensity-v0")`` builds :class:`LightIntensityEnv` with the
data-collection defaults (400 nodes, k = 20, budget 6-8, random start and destination).
``gymnasium.make("offripp/Fruit3D-v0")`` builds :class:`Fruit3DEnv` with the reference's
training defaults (random layout, budget 7-9, 50^3 x 4 lattice); pass e.g. ``lattice_size``.
"""

import gymnasium as gym

from offripp.envs.fruit3d import Fruit3DEnv, FruitWorld
from offripp.envs.light import Instance, LightIntensityEnv

LIGHT_INTENSITY_ID = "offripp/LightIntensity-v0"
FRUIT3D_ID = "offripp/Fruit3D-v0"

if LIGHT_INTENSITY_ID not in gym.registry:
    # String entry point: other tools (Minari, gym.make in a subprocess) can rebuild it.
    gym.register(id=LIGHT_INTENSITY_ID, entry_point="offripp.envs.light.env:LightIntensityEnv",
                 max_episode_steps=None)

if FRUIT3D_ID not in gym.registry:
    gym.register(id=FRUIT3D_ID, entry_point="offripp.envs.fruit3d.env:Fruit3DEnv", max_episode_steps=None)

__all__ = ["LightIntensityEnv", "Instance", "LIGHT_INTENSITY_ID", "Fruit3DEnv", "FruitWorld", "FRUIT3D_ID"]
