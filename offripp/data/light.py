"""Light datasets: stored episodes, their verified replay, and their arrays for training.

A light shard (:data:`offripp.data.format.SHARD_KEYS`) holds per episode its instance
(graph nodes, field components, budget), the stored positional encoding, the actions, the
nodes moved to, the rewards, the measurements and the final metrics. Observations are not
stored: :func:`replay` plays the stored actions in
:class:`~offripp.envs.light.LightIntensityEnv` on the stored instance, applying the stored
measurement values (so noisy and real-robot logs rebuild exactly), and checks every step
against the data; a mismatch is a :class:`~offripp.data.format.DatasetError`.
:mod:`offripp.data.fruit3d` is the same for the fruit3d task.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from offripp.config import LightConfig
from offripp.data.format import DatasetError, replay_matches
from offripp.envs.light import Instance, InstanceError, LightIntensityEnv
from offripp.envs.light.graph import POS_ENCODING_DIM

__all__ = ["EpisodeData", "episodes_of_shard", "check_shard_shapes", "episode_arrays",
           "episode_piece_rest"]


@dataclass(eq=False)
class EpisodeData:
    """One stored episode (T transitions). Arrays are copies, independent of the shard.

    ``instance`` (graph nodes, ground-truth field, budget) is the static part;
    ``pos_encoding`` (n, 32) float16 the stored encoding; per step: ``action`` (T,) int8
    slot, ``node`` (T,) int16 node moved to, ``reward`` (T,) float64, ``behaviour_probs``
    (T, k) float16 (meaningful when ``has_probs``); measurements of step t are
    ``measurement_points[o[t]:o[t+1]]`` / ``measurement_values[...]`` with
    ``o = measurement_offsets`` (T + 1,), see :meth:`measurements`. ``solver_scores`` (T, k)
    float32 is a solver behaviour's (or labeller's) per-slot route scores and ``solver_action``
    (T,) int8 a labeller's chosen slots (each ``None`` when the shard has none,
    :data:`offripp.data.format.OPTIONAL_SHARD_KEYS`).
    """

    index: int
    seed: int
    instance: Instance
    pos_encoding: np.ndarray
    action: np.ndarray
    node: np.ndarray
    reward: np.ndarray
    behaviour_probs: np.ndarray
    has_probs: bool
    measurement_offsets: np.ndarray
    measurement_points: np.ndarray
    measurement_values: np.ndarray
    terminated: bool
    truncated: bool
    final_cov_trace: float
    final_rmse: float
    remaining_budget: float
    env_config: LightConfig
    source: str = "<memory>"  # shard file, for error messages
    solver_scores: np.ndarray | None = None
    solver_action: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.action)

    @property
    def budget(self) -> float:
        return self.instance.budget

    @property
    def num_nodes(self) -> int:
        return self.instance.num_nodes

    @property
    def episode_return(self) -> float:
        return float(self.reward.sum())

    def measurements(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (m, 2), values (m,)) measured during step t."""
        a, b = self.measurement_offsets[t], self.measurement_offsets[t + 1]
        return self.measurement_points[a:b], self.measurement_values[a:b]

    def make_env(self, include_pos_encoding: bool = True) -> LightIntensityEnv:
        """The dataset's environment on this episode's instance (masked actions raise)."""
        kwargs = {key: value for key, value in self.env_config.env_kwargs().items()
                  if key not in ("num_nodes", "k", "budget_range")}
        # Rows of the visited nodes only (the env's default, explicit here: a replay never
        # needs all pairs); the observations are bit-identical either way.
        return LightIntensityEnv.from_instance(self.instance, k=self.env_config.k, invalid_action="raise",
                                               include_pos_encoding=include_pos_encoding,
                                               all_pairs_shortest_paths=False, **kwargs)

    def observations(self, verify_encoding: bool = True) -> list[dict[str, Any]]:
        """The T + 1 observations s_0 ... s_T, bit-identical to those the env produced during
        collection (same keys and dtypes). ``verify_encoding=False`` skips recomputing the
        positional encoding (uses the stored one). Raises DatasetError if the replay does not
        reproduce the stored episode."""
        observations: list[dict[str, Any]] = []
        replay(self, observations.append, verify_encoding)
        return observations

    def where(self) -> str:
        return f"{self.source}: episode {self.index}"


def replay(episode: EpisodeData, visit, verify_encoding: bool) -> None:
    """Replay ``episode`` calling ``visit(obs)`` for s_0 ... s_T; checks every step."""
    where = episode.where()
    stored_encoding = episode.pos_encoding.astype(np.float32)
    try:
        env = episode.make_env(include_pos_encoding=verify_encoding)
        obs, _ = env.reset()
    except (InstanceError, ValueError) as err:
        raise DatasetError(f"{where}: the stored instance does not load ({err})") from None
    if verify_encoding:
        if not (obs["pos_encoding"].dtype == stored_encoding.dtype
                and np.array_equal(obs["pos_encoding"], stored_encoding)):
            raise DatasetError(f"{where}: the stored positional encoding differs from the env's")
    else:
        stored_encoding.flags.writeable = False
        obs["pos_encoding"] = stored_encoding.copy()
    visit(obs)
    offsets = episode.measurement_offsets
    k = env.k
    for t in range(len(episode.action)):
        action, node = int(episode.action[t]), int(episode.node[t])
        current = env.current_node
        if current == 0 or env.steps >= env.max_steps:
            raise DatasetError(f"{where}, step {t}: the episode had already ended (destination or step cap)")
        if not 0 <= action < k or not obs["action_mask"][action]:
            raise DatasetError(f"{where}, step {t}: action {action} is not allowed at node {current}")
        if int(env.graph.neighbors[current, action]) != node:
            raise DatasetError(f"{where}, step {t}: slot {action} of node {current} leads to node "
                               f"{int(env.graph.neighbors[current, action])}, the dataset says {node}")
        try:
            reward = env.move_to(node, measured_values=episode.measurement_values[offsets[t]:offsets[t + 1]])
        except ValueError as err:
            raise DatasetError(f"{where}, step {t}: the dataset does not match its instance ({err})") from None
        if not replay_matches(reward, episode.reward[t], "light"):
            raise DatasetError(f"{where}, step {t}: replayed reward {reward!r} differs from the stored "
                               f"{float(episode.reward[t])!r}")
        obs = env.observation()  # what env.step would have returned
        if not verify_encoding:
            obs["pos_encoding"] = stored_encoding.copy()
        visit(obs)
    if not np.array_equal(env.measurement_points, episode.measurement_points):
        raise DatasetError(f"{where}: the stored measurement points differ from the env's "
                           "(the dataset does not match its instance)")
    terminated = env.current_node == 0
    truncated = not terminated and env.steps >= env.max_steps
    if (terminated, truncated) != (episode.terminated, episode.truncated):
        raise DatasetError(f"{where}: the replay ends with terminated={terminated}, truncated={truncated}; "
                           f"the dataset says {episode.terminated}, {episode.truncated}")
    for name, replayed, stored in (("Tr(P)", env.cov_trace, episode.final_cov_trace),
                                   ("RMSE", env.rmse, episode.final_rmse),
                                   ("remaining budget", env.remaining_budget, episode.remaining_budget)):
        if not replay_matches(replayed, stored, "light"):
            raise DatasetError(f"{where}: replayed final {name} {replayed!r} differs from the stored {stored!r}")


def episodes_of_shard(arrays: dict[str, np.ndarray], env_config: LightConfig, source: str,
                      order: Iterable[int] | None = None) -> Iterator[EpisodeData]:
    """The episodes of one loaded shard (``order``: their positions in it, default all) as
    :class:`EpisodeData`; ``source`` names the shard in errors. Used by the replay and by
    the state cache (:mod:`offripp.data.cache`)."""
    no, fo, so, mo = (arrays[key] for key in ("node_offsets", "field_offsets", "step_offsets",
                                                "measurement_offsets"))
    for j in (range(len(arrays["episode_index"])) if order is None else order):
        n0, n1, f0, f1, s0, s1 = no[j], no[j + 1], fo[j], fo[j + 1], so[j], so[j + 1]
        m0, m1 = mo[s0], mo[s1]
        index = int(arrays["episode_index"][j])
        try:
            instance = Instance(arrays["node_coords"][n0:n1].copy(), arrays["field_means"][f0:f1].copy(),
                                arrays["field_sigmas"][f0:f1].copy(), float(arrays["budget"][j]),
                                env_config.field_order)
        except InstanceError as err:
            raise DatasetError(f"{source}: episode {index}: invalid instance ({err})") from None
        yield EpisodeData(
            index=index, seed=int(arrays["episode_seed"][j]), instance=instance,
            pos_encoding=arrays["pos_encoding"][n0:n1].copy(), action=arrays["action"][s0:s1].copy(),
            node=arrays["node"][s0:s1].copy(), reward=arrays["reward"][s0:s1].copy(),
            behaviour_probs=arrays["behaviour_probs"][s0:s1].copy(), has_probs=bool(arrays["has_probs"][j]),
            measurement_offsets=(mo[s0:s1 + 1] - m0).astype(np.int64),
            measurement_points=arrays["measurement_points"][m0:m1].copy(),
            measurement_values=arrays["measurement_values"][m0:m1].copy(),
            terminated=bool(arrays["terminated"][j]), truncated=bool(arrays["truncated"][j]),
            final_cov_trace=float(arrays["final_cov_trace"][j]), final_rmse=float(arrays["final_rmse"][j]),
            remaining_budget=float(arrays["remaining_budget"][j]), env_config=env_config, source=source,
            solver_scores=arrays["solver_scores"][s0:s1].copy() if "solver_scores" in arrays else None,
            solver_action=arrays["solver_action"][s0:s1].copy() if "solver_action" in arrays else None)


def check_shard_shapes(arrays: dict[str, np.ndarray], k: int, path: Path) -> None:
    """Shape checks that format.check_shard_structure leaves out (trailing dimensions)."""
    for key, shape in (("node_coords", (2,)), ("pos_encoding", (POS_ENCODING_DIM,)), ("field_means", (2,)),
                       ("field_sigmas", (2,)), ("behaviour_probs", (k,)), ("measurement_points", (2,))):
        if arrays[key].shape[1:] != shape:
            raise DatasetError(f"{path}: array {key} has shape {arrays[key].shape}, expected (*, {shape[0]})")
    for key in ("action", "node", "reward", "measurement_values", "episode_index"):
        if arrays[key].ndim != 1:
            raise DatasetError(f"{path}: array {key} should be one-dimensional, has shape {arrays[key].shape}")
    if len(arrays["action"]) and (arrays["action"].min() < 0 or arrays["action"].max() >= k):
        raise DatasetError(f"{path}: actions outside the {k} neighbour slots")
    if np.any(np.diff(arrays["node_offsets"]) < 2) or np.any(np.diff(arrays["field_offsets"]) < 1):
        raise DatasetError(f"{path}: an episode has fewer than 2 nodes or no field component")
    if np.any(np.diff(arrays["step_offsets"]) < 1):
        raise DatasetError(f"{path}: an episode has no steps")


def episode_arrays(episode: EpisodeData, verify_encoding: bool) -> dict[str, np.ndarray]:
    """States s_0 ... s_T of a replayed episode as stacked arrays, plus its transitions."""
    T, n, k = len(episode.action), episode.num_nodes, episode.env_config.k
    node_features = np.empty((T + 1, n, 4), np.float32)
    budget = np.empty((T + 1, n, 1), np.float32)
    current = np.empty(T + 1, np.int64)
    slots = np.empty((T + 1, k), np.int64)
    mask = np.empty((T + 1, k), np.bool_)
    row = 0

    def visit(obs: dict[str, Any]) -> None:
        nonlocal row
        node_features[row] = obs["node_features"]
        budget[row] = obs["budget_feature"]
        c = obs["current_node"]
        current[row] = c
        slots[row] = obs["neighbors"][c]
        mask[row] = obs["action_mask"] > 0
        row += 1

    replay(episode, visit, verify_encoding)
    return {"node_features": node_features, "budget_feature": budget, "current": current,
            "neighbor_slots": slots, "action_mask": mask,
            **episode_piece_rest(episode.pos_encoding, episode.action, episode.reward, episode.behaviour_probs,
                                 episode.has_probs, episode.index, episode.terminated)}


def episode_piece_rest(pos_encoding: np.ndarray, action: np.ndarray, reward: np.ndarray,
                       behaviour_probs: np.ndarray, has_probs: bool, index: int,
                       terminated: bool) -> dict[str, np.ndarray]:
    """Everything of an episode's pool piece but its state arrays: the encoding, the row
    indices of s_t and s_{t+1}, and the transitions (shared by the replay and the state cache)."""
    T = len(action)
    done = np.zeros(T, np.bool_)
    done[-1] = True
    terminal = np.zeros(T, np.bool_)
    terminal[-1] = terminated
    return {
        "pos_encoding": pos_encoding.astype(np.float32)[None], "size": np.array([len(pos_encoding)]),
        "state_row": np.arange(T), "next_row": np.arange(1, T + 1), "pos_id": np.zeros(T, np.int64),
        "action": action.astype(np.int64), "reward": reward.astype(np.float32),
        "done": done, "terminal": terminal, "behaviour_probs": behaviour_probs.astype(np.float32),
        "has_probs": np.full(T, bool(has_probs)), "episode_index": np.full(T, int(index), np.int64),
        "step": np.arange(T, dtype=np.int64),
    }
