"""Environments. Importing this module registers them with Gymnasium.

``gymnasium.make("offripp/LightIntensity-v0")`` builds :class:`LightIntensityEnv` with the
data-collection defaults (400 nodes, k = 20, budget 6-8, random start and destination).
"""

import gymnasium as gym

from offripp.envs.light import Instance, LightIntensityEnv

LIGHT_INTENSITY_ID = "offripp/LightIntensity-v0"

if LIGHT_INTENSITY_ID not in gym.registry:
    # String entry point: other tools (Minari, gym.make in a subprocess) can rebuild it.
    gym.register(id=LIGHT_INTENSITY_ID, entry_point="offripp.envs.light.env:LightIntensityEnv",
                 max_episode_steps=None)

__all__ = ["LightIntensityEnv", "Instance", "LIGHT_INTENSITY_ID"]
