"""Training algorithms, one file each: ``ppo`` (online CAtNIPP), ``offripp`` (BCQ), ``bc`` and
``ppo_offline`` (the paper's "CAtNIPP (offline trained)" baseline).

``train_offline`` is the one-call entry point for the three offline algorithms, used by
``offripp train`` and ``offripp reproduce``::

    from offripp.algos import train_offline
    from offripp.algos.offripp import offripp_preset

    model = train_offline("offripp", "runs/greedy-data", "runs/my-offripp", offripp_preset("quick"))
    # deploy it: offripp.planners.make_planner(f"offripp:{model.parent}")
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from offripp.algos.trainer import FitOptions
    from offripp.config import ConfigBase
    from offripp.data.reader import OfflineDataset

OFFLINE_ALGOS = ("offripp", "bc", "ppo-offline")


def offline_config(algo: str, preset: str | None = None, path: str | Path | None = None,
                   task: str = "light") -> "ConfigBase":
    """The training config of an offline algorithm: loaded from ``path`` (a saved config
    file), else the named ``preset``, else the default preset ("paper" for OffRIPP and BC;
    for offline PPO the PPO recipe of the ``task``: "reference" on light, "fruit3d" on fruit3d)."""
    if algo == "offripp":
        from offripp.algos.offripp import OffRIPPConfig as config_class, offripp_preset as named
        default = "paper"
    elif algo == "bc":
        from offripp.algos.bc import BCConfig as config_class, bc_preset as named
        default = "paper"
    elif algo == "ppo-offline":
        from offripp.algos.ppo import PPOConfig as config_class, ppo_preset as named
        default = "fruit3d" if task == "fruit3d" else "reference"
    else:
        raise ValueError(f"unknown offline algorithm {algo!r}; choose one of {', '.join(OFFLINE_ALGOS)}")
    if path is not None:
        return config_class.load(path)
    return named(preset or default)


def train_offline(algo: str, dataset: "str | Path | OfflineDataset", run_dir: str | Path,
                  config: "ConfigBase | None" = None, progress: bool = True, ppo_passes: float = 1.0,
                  overwrite: bool = False, options: "FitOptions | None" = None) -> Path:
    """Train ``algo`` ("offripp", "bc" or "ppo-offline") on a collected dataset; return the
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
    from offripp.algos.trainer import FitOptions
    from offripp.config import ConfigError
    from offripp.data.reader import OfflineDataset
    from offripp.data.sequences import dataset_sequences, dataset_sha256
    from offripp.nets.checkpoint import load_checkpoint, training_finished

    options = options or FitOptions(progress=progress, overwrite=overwrite)
    model = Path(run_dir) / "model.pt"
    if not options.overwrite and model.exists() and training_finished(load_checkpoint(model)):
        raise ValueError(f"{run_dir} already holds a trained model ({model}); choose another run folder, "
                         "delete it, or overwrite it on purpose (--overwrite, overwrite=True)")
    data = dataset if isinstance(dataset, OfflineDataset) else OfflineDataset(dataset)
    config = offline_config(algo, task=data.task).replace(task=data.task) if config is None else config
    if config.task != data.task:
        raise ConfigError(f"{data.directory} is a {data.task} dataset, but the {type(config).__name__} is for task "
                          f"{config.task!r}; set its \"task\" to {data.task!r}")
    metadata = {"path": str(data.directory), "task": data.task, "behaviour": data.behaviour,
                "episodes": data.num_episodes, "transitions": data.num_transitions, "sha256": dataset_sha256(data)}
    seed = config.seed

    def episodes(epoch: int):
        # Lazy: a resume skips the episodes trained on before its checkpoint without rebuilding
        # them; the order and the observations are those of eager sequences.
        return dataset_sequences(data, epoch, seed, lazy=True)

    if algo == "offripp":
        from offripp.algos.offripp import train_offripp
        return train_offripp(config, episodes, run_dir, data.num_transitions, metadata=metadata, options=options)
    if algo == "bc":
        from offripp.algos.bc import train_bc
        return train_bc(config, episodes, run_dir, data.num_transitions, metadata=metadata, options=options)
    from offripp.algos.ppo_offline import train_ppo_offline
    return train_ppo_offline(config, episodes, run_dir, data.num_transitions, ppo_passes, metadata=metadata,
                             options=options)
