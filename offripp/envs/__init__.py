"""Environments: one registration point and one factory.

:data:`ENVS` maps each task (:data:`offripp.config.TASKS`) to its env class, and
:func:`make_env` builds the env a task config describes; collection, replay, evaluation and
training all build their envs through it. Importing this module also registers both envs
with Gymnasium.

``gymnasium.make("offripp/LightIntensity-v0")`` builds :class:`LightIntensityEnv` with the
data-collection defaults (400 nodes, k = 20, budget 6-8, random start and destination).
``gymnasium.make("offripp/Fruit3D-v0")`` builds :class:`Fruit3DEnv` with the reference's
training defaults (random layout, budget 7-9, 50^3 x 4 lattice); pass e.g. ``lattice_size``.
"""

from typing import Any

import gymnasium as gym

from offripp.config import Fruit3DConfig, LightConfig, task_of_env_config
from offripp.envs.fruit3d import Fruit3DEnv, FruitWorld
from offripp.envs.light import Instance, LightIntensityEnv

ENVS: dict[str, type[gym.Env]] = {"light": LightIntensityEnv, "fruit3d": Fruit3DEnv}


def make_env(config: LightConfig | Fruit3DConfig, **options: Any) -> LightIntensityEnv | Fruit3DEnv:
    """The env that ``config`` (a task's env config) describes, with ``options`` (e.g.
    ``invalid_action="raise"``, ``render_mode``) added to or overriding its keyword arguments."""
    return ENVS[task_of_env_config(config)](**{**config.env_kwargs(), **options})

LIGHT_INTENSITY_ID = "offripp/LightIntensity-v0"
FRUIT3D_ID = "offripp/Fruit3D-v0"

if LIGHT_INTENSITY_ID not in gym.registry:
    # String entry point: other tools (Minari, gym.make in a subprocess) can rebuild it.
    gym.register(id=LIGHT_INTENSITY_ID, entry_point="offripp.envs.light.env:LightIntensityEnv",
                 max_episode_steps=None)

if FRUIT3D_ID not in gym.registry:
    gym.register(id=FRUIT3D_ID, entry_point="offripp.envs.fruit3d.env:Fruit3DEnv", max_episode_steps=None)

__all__ = ["ENVS", "make_env", "LightIntensityEnv", "Instance", "LIGHT_INTENSITY_ID", "Fruit3DEnv", "FruitWorld",
           "FRUIT3D_ID"]
