"""Training algorithms, one file each: ``ppo`` (online CAtNIPP), ``offripp`` (BCQ), ``bc`` and
``ppo_offline`` (the paper's "CAtNIPP (offline trained)" baseline).

:data:`ALGORITHMS` registers the offline algorithms: each entry says its config class and
presets, how it trains (through the shared fit loop of :mod:`offripp.algos.trainer`), which
planner spec plays a trained run, and its row in the paper's tables. ``train_offline`` is
the one-call entry point, used by ``offripp train`` and ``offripp reproduce``::

    from offripp.algos import train_offline
    from offripp.algos.offripp import offripp_preset

    model = train_offline("offripp", "runs/greedy-data", "runs/my-offripp", offripp_preset("quick"))
    # deploy it: offripp.planners.make_planner(f"offripp:{model.parent}")

A new offline algorithm is one file with its config, its :class:`~offripp.algos.trainer.OfflineAlgorithm`
(network, loss and update) and a train function, plus one :func:`register_algorithm` call here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from offripp.algos.bc import BCConfig, bc_preset, init_checkpoint, train_bc
from offripp.algos.offripp import OffRIPPConfig, offripp_preset, train_offripp
from offripp.algos.ppo import PPOConfig, ppo_preset
from offripp.algos.ppo_offline import train_ppo_offline
from offripp.algos.trainer import FitOptions
from offripp.config import ConfigBase, ConfigError
from offripp.shipped import resolve_model_path
from offripp.io import sha256_file
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import as_datasets, dataset_sequences, dataset_sha256, waypoint_sequence
from offripp.nets.checkpoint import load_checkpoint, training_finished

# (config, episodes_per_epoch, run_dir, num_transitions, passes, metadata, options) -> model path
TrainFunction = Callable[..., Path]


@dataclass(frozen=True)
class AlgorithmSpec:
    """An offline algorithm as the rest of offripp sees it.

    ``default_presets`` maps a task to the preset a training takes when none is named
    (``"*"``: every other task); ``planner`` turns a run folder into the method spec that
    plays the trained model (:func:`offripp.planners.make_planner`); ``row_name`` is its row
    in the paper's tables (``task_row_names`` where a table names it otherwise); ``learns_q``:
    it learns a Q-function, whose propagation ``offripp q-check`` tests; ``passes_outside_config``:
    its passes over the data are an argument of the training (``ppo_passes``, ``offripp train
    --epochs``), because its config's ``epochs`` mean something else (PPO epochs per batch);
    ``train_flags``: the config fields that ``offripp train`` sets from flags of the same name;
    ``sampled_planner``: the method spec that plays the trained model sampling its moves from its
    policy (None: it has no policy to sample), which the tables and model cards add as a row of
    its own where the dataset's behaviour samples (fruit3d's PPO snapshots).
    """

    name: str
    config_class: type[ConfigBase]
    preset: Callable[[str], ConfigBase]
    default_presets: Mapping[str, str]
    train: TrainFunction
    planner: Callable[[Path], str]
    row_name: str
    task_row_names: Mapping[str, str] = field(default_factory=dict)
    learns_q: bool = False
    passes_outside_config: bool = False
    train_flags: tuple[str, ...] = ()
    sampled_planner: Callable[[Path], str] | None = None

    def default_preset(self, task: str) -> str:
        return self.default_presets.get(task, self.default_presets["*"])

    def row(self, task: str) -> str:
        return self.task_row_names.get(task, self.row_name)


ALGORITHMS: dict[str, AlgorithmSpec] = {}


def register_algorithm(spec: AlgorithmSpec) -> None:
    """Make ``spec.name`` usable by ``train_offline``, ``offripp train --algo`` and the tables."""
    ALGORITHMS[spec.name] = spec


def _train_offripp(config: OffRIPPConfig, episodes, run_dir, num_transitions: int, passes: float,
                   metadata: dict[str, Any], options: FitOptions) -> Path:
    # OffRIPP takes its passes over the data from config.epochs.
    return train_offripp(config, episodes, run_dir, num_transitions, metadata=metadata, options=options)


def _train_bc(config: BCConfig, episodes, run_dir, num_transitions: int, passes: float,
              metadata: dict[str, Any], options: FitOptions) -> Path:
    return train_bc(config, episodes, run_dir, num_transitions, metadata=metadata, options=options)


def _train_ppo_offline(config: PPOConfig, episodes, run_dir, num_transitions: int, passes: float,
                       metadata: dict[str, Any], options: FitOptions) -> Path:
    # Offline PPO's config.epochs are PPO epochs per batch; the passes over the data are separate.
    return train_ppo_offline(config, episodes, run_dir, num_transitions, passes, metadata=metadata, options=options)


def _bc_planner(run: Path) -> str:
    """``bc:RUN``, or ``waypoint:RUN`` for a run trained with waypoint targets (its
    ``config.json`` has ``waypoint_steps``), whose pointer scores nodes, not slots."""
    config = resolve_model_path(run) / "config.json"  # a shipped models/... run from any folder
    waypoints = config.is_file() and json.loads(config.read_text()).get("waypoint_steps")
    return f"waypoint:{run}" if waypoints else f"bc:{run}"


register_algorithm(AlgorithmSpec(
    name="offripp", config_class=OffRIPPConfig, preset=offripp_preset, default_presets={"*": "paper"},
    train=_train_offripp, planner=lambda run: f"offripp:{run}", row_name="OffRIPP", learns_q=True,
    train_flags=("epochs", "threshold", "threshold_rule")))
register_algorithm(AlgorithmSpec(
    name="bc", config_class=BCConfig, preset=bc_preset, default_presets={"*": "paper"},
    train=_train_bc, planner=_bc_planner, row_name="BC",
    sampled_planner=lambda run: f"bc:path={run},mode=sample",
    train_flags=("epochs", "actions", "init_from", "score_temperature", "offset_penalty", "weight_average")))
register_algorithm(AlgorithmSpec(
    name="ppo-offline", config_class=PPOConfig, preset=ppo_preset,
    default_presets={"fruit3d": "fruit3d", "*": "reference"}, train=_train_ppo_offline,
    planner=lambda run: f"catnipp:{Path(run) / 'model.pt'}", row_name="CAtNIPP (Offline Trained)",
    task_row_names={"fruit3d": "3D RL-based IPP (Offline Trained)"}, passes_outside_config=True,
    # its arg-max can turn on the spot until the step cap, as the PPO snapshots' does (docs/results.md)
    sampled_planner=lambda run: f"catnipp:path={Path(run) / 'model.pt'},mode=sample"))

OFFLINE_ALGOS = tuple(ALGORITHMS)


def algorithm(name: str) -> AlgorithmSpec:
    """The registered offline algorithm ``name``; ValueError naming the known ones otherwise."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown offline algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]


def offline_config(algo: str, preset: str | None = None, path: str | Path | None = None,
                   task: str = "light") -> ConfigBase:
    """The training config of an offline algorithm: loaded from ``path`` (a saved config
    file), else the named ``preset``, else the algorithm's default preset for ``task``
    ("paper" for OffRIPP and BC; for offline PPO the PPO recipe of the task: "reference" on
    light, "fruit3d" on fruit3d)."""
    spec = algorithm(algo)
    if path is not None:
        return spec.config_class.load(path)
    return spec.preset(preset or spec.default_preset(task))


def _check_solver_arrays(datasets: list[OfflineDataset], actions: str, temperature: float | None) -> None:
    """Refuse solver targets that no dataset has (they would silently train on the executed moves)."""
    if actions != "solver" and temperature is None:
        return
    present = set().union(*(one.optional_arrays() for one in datasets))
    names = ", ".join(str(one.directory) for one in datasets)
    if temperature is not None and "solver_scores" not in present:
        raise ConfigError(f"score_temperature (--score-temperature) imitates a solver's per-slot scores, but {names} "
                          "holds none (collect with --behaviour raor or --labeller raor)")
    if actions == "solver" and not present & {"solver_action", "solver_scores"}:
        raise ConfigError(f"actions='solver' (--actions solver) imitates a solver's moves, but {names} is neither a "
                          "solver's data nor a labelled collection (--behaviour raor, --labeller raor)")


def _trained_env(data: OfflineDataset) -> dict[str, Any]:
    """The env settings that datasets trained together must share: all but the range the
    collection drew its episodes' budgets from. Each dataset replays its episodes with its own
    settings and every episode keeps its own budget, so rounds collected at other budgets
    (a wider training range) are the same observations and rewards of the same env."""
    return {key: value for key, value in data.env_config.to_dict().items() if key != "budget_range"}


def train_offline(algo: str, dataset: str | Path | OfflineDataset | list[str | Path | OfflineDataset], run_dir: str | Path,
                  config: ConfigBase | None = None, progress: bool = True, ppo_passes: float = 1.0,
                  overwrite: bool = False, options: FitOptions | None = None) -> Path:
    """Train ``algo`` (a name in :data:`ALGORITHMS`: "offripp", "bc" or "ppo-offline") on a collected dataset; return the
    path of the written ``model.pt``.

    ``config`` is the algorithm's config (``OffRIPPConfig``, ``BCConfig`` or ``PPOConfig``;
    default ``offline_config(algo)``); its ``seed`` also orders the episodes of every
    epoch, so one config gives one model. ``run_dir`` gets ``config.json``, ``log.csv`` and
    ``model.pt``; the checkpoint also records the dataset's path, behaviour and size. ``ppo_passes``
    is the number of passes over the data for offline PPO, whose config's ``epochs`` means
    PPO epochs per batch (OffRIPP and BC take their passes from ``config.epochs``).

    Training runs in the shared fit loop (:func:`offripp.algos.trainer.fit`), which writes a
    resumable checkpoint at least every 10 minutes: calling this again on the ``run_dir`` of
    an unfinished training continues it exactly (same config; the dataset's SHA-256, see
    :func:`~offripp.data.sequences.dataset_sha256`, must be the recorded one). A ``run_dir``
    that already holds a finished model raises ValueError unless ``overwrite``. ``options``
    (:class:`~offripp.algos.trainer.FitOptions`: checkpoint cadence, in-progress copy,
    TensorBoard) defaults to ``FitOptions(progress=progress, overwrite=overwrite)``.

    The task (light or fruit3d, which picks the network) is the dataset's, from its manifest:
    the default config takes it; a given ``config`` whose ``task`` differs raises ConfigError.
    """
    spec = algorithm(algo)
    options = options or FitOptions(progress=progress, overwrite=overwrite)
    model = Path(run_dir) / "model.pt"
    if not options.overwrite and model.exists() and training_finished(load_checkpoint(model)):
        raise ValueError(f"{run_dir} already holds a trained model ({model}); choose another run folder, "
                         "delete it, or overwrite it on purpose (--overwrite, overwrite=True)")
    datasets = [one if isinstance(one, OfflineDataset) else OfflineDataset(one) for one in as_datasets(dataset)]
    if not datasets:
        raise ValueError("train_offline needs at least one dataset")
    data = datasets[0]
    for other in datasets[1:]:  # rounds of one growing dataset: one task, one env
        if other.task != data.task or _trained_env(other) != _trained_env(data):
            raise ConfigError(f"{other.directory} and {data.directory} are not of one task and env configuration; "
                              "only datasets collected with the same env settings (budget ranges aside) "
                              "train together")
    config = offline_config(algo, task=data.task).replace(task=data.task) if config is None else config
    if config.task != data.task:
        raise ConfigError(f"{data.directory} is a {data.task} dataset, but the {type(config).__name__} is for task "
                          f"{config.task!r}; set its \"task\" to {data.task!r}")
    metadata = {"path": str(data.directory), "task": data.task,
                "behaviour": " + ".join(one.behaviour for one in datasets),
                "episodes": sum(one.num_episodes for one in datasets),
                "transitions": sum(one.num_transitions for one in datasets), "sha256": dataset_sha256(datasets)}
    if len(datasets) > 1:
        metadata["paths"] = [str(one.directory) for one in datasets]
    seed = config.seed
    # What the sequences' actions are: BC may imitate a solver's labels (BCConfig.actions).
    actions = getattr(config, "actions", "action")
    temperature = getattr(config, "score_temperature", None)
    _check_solver_arrays(datasets, actions, temperature)
    if getattr(config, "init_from", None):  # the starting weights, so a round's model can be re-made and checked
        metadata["init_sha256"] = sha256_file(init_checkpoint(config.init_from))
    source = datasets if len(datasets) > 1 else data

    every = int(getattr(config, "waypoint_steps", 0))

    def episodes(epoch: int):
        # Lazy: a resume skips the episodes trained on before its checkpoint without rebuilding
        # them; the order and the observations are those of eager sequences.
        sequences = dataset_sequences(source, epoch, seed, lazy=True, actions=actions, score_temperature=temperature)
        return (waypoint_sequence(one, every) for one in sequences) if every else sequences

    # a pass over waypoint sequences is a pass over their decisions, one per ``every`` moves
    decisions = (sum(len(one.actions) for one in episodes(0)) if every else metadata["transitions"])
    return spec.train(config, episodes, run_dir, decisions, ppo_passes, metadata, options)
