"""Fruit3d datasets: stored episodes and their verified replay.

A fruit3d shard (:data:`offripp.data.format.FRUIT3D_SHARD_KEYS`) holds per episode only the
reset seed, the actions and what the checks and the training use (rewards, how it ended,
final metrics, behaviour probabilities). :class:`~offripp.envs.fruit3d.Fruit3DEnv` is
deterministic given the reset seed and the actions, so the observations are rebuilt by
playing the stored actions in a fresh env of the dataset's :class:`~offripp.config.Fruit3DConfig`
reset with the stored seed (lazily: :meth:`Fruit3DEpisodeData.observations` replays when
called).

Every replay is verified, because a changed env (code, numerics) or a damaged file must
never silently yield wrong data: the drawn budget, every action's feasibility and target
node, every reward (to :data:`~offripp.data.format.REPLAY_TOLERANCE`, so that a dataset from
another machine's BLAS replays), how the episode ended, and the final detection rate, trace and
remaining budget. Any mismatch is a :class:`~offripp.data.format.DatasetError`
naming the shard, the episode and the step.

Cost: the replay is the env's cost (one GP update over the lattice per measurement, ~8-10 CPU
ms per step at lattice 50 on one core, ``offripp bench fruit3d``); ``offripp dataset cache DIR`` pays it once per shard
(:mod:`offripp.data.cache`, fruit3d keys), after which training reads the observations from
the cache.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from offripp.config import Fruit3DConfig
from offripp.data.format import DatasetError, replay_matches
from offripp.envs import make_env
from offripp.envs.fruit3d import NUM_ACTION_NODES, Fruit3DEnv

__all__ = ["Fruit3DEpisodeData", "replay_env", "replay_fruit3d", "fruit3d_episodes_of_shard",
           "check_fruit3d_shard_shapes"]


def replay_env(config: Fruit3DConfig) -> Fruit3DEnv:
    """A fresh env of ``config`` with masked actions raising: the one env construction both
    collection and replay use, so that an episode replays in exactly the env it was played in."""
    return make_env(config, invalid_action="raise")


@dataclass(eq=False)
class Fruit3DEpisodeData:
    """One stored fruit3d episode (T transitions); arrays are copies, independent of the shard.

    ``seed`` is the env's reset seed; per step: ``action`` (T,) int8 slot, ``node`` (T,) int8
    action-node moved to, ``reward`` (T,) float64, ``behaviour_probs`` (T, 80) float16
    (meaningful when ``has_probs``). ``config`` is the dataset's env configuration.
    """

    index: int
    seed: int
    budget: float
    action: np.ndarray
    node: np.ndarray
    reward: np.ndarray
    behaviour_probs: np.ndarray
    has_probs: bool
    terminated: bool
    truncated: bool
    final_detection_rate: float
    final_cov_trace: float
    remaining_budget: float
    config: Fruit3DConfig
    source: str = "<memory>"  # shard file, for error messages

    def __len__(self) -> int:
        return len(self.action)

    @property
    def episode_return(self) -> float:
        return float(self.reward.sum())

    def where(self) -> str:
        return f"{self.source}: episode {self.index}"

    def make_env(self) -> Fruit3DEnv:
        """A fresh env of the dataset's configuration (masked actions raise), not yet reset."""
        return replay_env(self.config)

    def observations(self) -> list[dict[str, Any]]:
        """The T + 1 observations s_0 ... s_T, bit-identical to those the env produced during
        collection. Raises DatasetError if the replay does not reproduce the stored episode."""
        observations: list[dict[str, Any]] = []
        replay_fruit3d(self, observations.append)
        return observations


def replay_fruit3d(episode: Fruit3DEpisodeData, visit: Callable[[dict[str, Any]], None]) -> None:
    """Replay ``episode`` in a fresh env, calling ``visit(obs)`` for s_0 ... s_T; checks every step."""
    where = episode.where()
    env = episode.make_env()
    obs, info = env.reset(seed=episode.seed)
    if info["budget"] != episode.budget:
        raise DatasetError(f"{where}: the env draws budget {info['budget']!r} from the stored seed, the dataset "
                           f"says {episode.budget!r} (another env version or configuration?)")
    visit(obs)
    terminated = truncated = False
    for t in range(len(episode.action)):
        action, node = int(episode.action[t]), int(episode.node[t])
        if terminated or truncated:
            raise DatasetError(f"{where}, step {t}: the episode had already ended (no affordable move or step cap)")
        current = int(obs["current_node"])
        if not 0 <= action < NUM_ACTION_NODES or not obs["action_mask"][action]:
            raise DatasetError(f"{where}, step {t}: action {action} is not allowed at node {current}")
        target = int(obs["neighbors"][current, action])
        if target != node:
            raise DatasetError(f"{where}, step {t}: slot {action} of node {current} leads to node {target}, "
                               f"the dataset says {node}")
        obs, reward, terminated, truncated, info = env.step(action)
        if not replay_matches(reward, episode.reward[t], "fruit3d"):
            raise DatasetError(f"{where}, step {t}: replayed reward {reward!r} differs from the stored "
                               f"{float(episode.reward[t])!r}")
        visit(obs)
    if (terminated, truncated) != (episode.terminated, episode.truncated):
        raise DatasetError(f"{where}: the replay ends with terminated={terminated}, truncated={truncated}; "
                           f"the dataset says {episode.terminated}, {episode.truncated}")
    for name, replayed, stored in (("detection rate", info["detection_rate"], episode.final_detection_rate),
                                   ("trace", info["cov_trace"], episode.final_cov_trace),
                                   ("remaining budget", info["remaining_budget"], episode.remaining_budget)):
        if not replay_matches(replayed, stored, "fruit3d"):
            raise DatasetError(f"{where}: replayed final {name} {replayed!r} differs from the stored {stored!r}")


def fruit3d_episodes_of_shard(arrays: dict[str, np.ndarray], config: Fruit3DConfig, source: str,
                              order: Iterable[int] | None = None) -> Iterator[Fruit3DEpisodeData]:
    """The episodes of one loaded fruit3d shard (``order``: their positions in it, default all);
    ``source`` names the shard in errors."""
    so = arrays["step_offsets"]
    for j in (range(len(arrays["episode_index"])) if order is None else order):
        s0, s1 = so[j], so[j + 1]
        yield Fruit3DEpisodeData(
            index=int(arrays["episode_index"][j]), seed=int(arrays["episode_seed"][j]),
            budget=float(arrays["budget"][j]), action=arrays["action"][s0:s1].copy(),
            node=arrays["node"][s0:s1].copy(), reward=arrays["reward"][s0:s1].copy(),
            behaviour_probs=arrays["behaviour_probs"][s0:s1].copy(), has_probs=bool(arrays["has_probs"][j]),
            terminated=bool(arrays["terminated"][j]), truncated=bool(arrays["truncated"][j]),
            final_detection_rate=float(arrays["final_detection_rate"][j]),
            final_cov_trace=float(arrays["final_cov_trace"][j]),
            remaining_budget=float(arrays["remaining_budget"][j]), config=config, source=source)


def check_fruit3d_shard_shapes(arrays: dict[str, np.ndarray], path: Path) -> None:
    """Shape and range checks that format.check_shard_structure leaves out."""
    if arrays["behaviour_probs"].shape[1:] != (NUM_ACTION_NODES,):
        raise DatasetError(f"{path}: array behaviour_probs has shape {arrays['behaviour_probs'].shape}, "
                           f"expected (*, {NUM_ACTION_NODES})")
    for key in ("action", "node", "reward", "episode_index", "episode_seed", "budget"):
        if arrays[key].ndim != 1:
            raise DatasetError(f"{path}: array {key} should be one-dimensional, has shape {arrays[key].shape}")
    for key in ("action", "node"):
        values = arrays[key]
        if len(values) and (values.min() < 0 or values.max() >= NUM_ACTION_NODES):
            raise DatasetError(f"{path}: {key} outside the {NUM_ACTION_NODES} action-nodes")
    if np.any(np.diff(arrays["step_offsets"]) < 1):
        raise DatasetError(f"{path}: an episode has no steps")
