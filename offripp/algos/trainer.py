"""The one fit loop of the offline algorithms (OffRIPP, BC, offline PPO).

An algorithm (:class:`OfflineAlgorithm`) supplies only its networks and optimizers
(``build``), one update on a batch of whole episodes (``update``), and the state that a
resume needs beyond the deployed weights (``training_state``). :func:`fit` owns everything
else:

* seeding (``torch.manual_seed(config.seed)`` before ``build``, so the initial weights are
  those of every earlier offripp version), torch threads, the device and data-parallel
  processes (``torchrun``: each process trains on a disjoint share of each batch's episodes,
  DistributedDataParallel averages the gradients, see :class:`Parallel`);
* the run folder: ``config.json``, ``log.csv`` (one row per update; appended on resume) and
  ``model.pt``; TensorBoard event files under ``tensorboard/`` on request;
* episodes grouped into batches of about ``batch_transitions`` decisions, the progress bar,
  and the transition budget (fractional epochs allowed);
* snapshots on request (``FitOptions.snapshot_every_steps``): the weights after every N updates
  as ``snapshots/stepNNNNNNN.pt``, to pick a model on held-out instances;
* checkpoints: ``model.pt`` is rewritten atomically (:func:`offripp.io.atomic_write`) at
  least every ``FitOptions.checkpoint_every_s`` seconds of training (default 10 minutes),
  every ``checkpoint_every_steps`` updates if set, after every epoch, and when the process
  receives SIGTERM or SIGINT. While training runs, ``model.pt`` carries ``complete: False``
  and a ``training`` entry holding the optimizer (and target network, schedule, sampler)
  state, every RNG (python, numpy, torch, CUDA), the epoch, the number of that epoch's
  episodes already trained on, the counters and the wall time; the finished model drops it
  (weights, config, counters, ``complete: True``) and is what ships.

Resume. Running the same training again on an unfinished run folder continues from its
checkpoint (``offripp train --resume RUN`` does the same without repeating the arguments).
It re-creates the epoch's episode order (a pure function of seed and epoch), skips the
episodes already trained on (lazy sequences are skipped without being rebuilt) and goes on.
On the same kind of process, CPU and thread count the result is bit-identical to an
uninterrupted run: both runs execute the same kernels on the same inputs in the same order,
which holds on any CPU, but a resume on another CPU kind, thread count or device is only
equal up to floating-point rounding. A checkpoint of another algorithm, of another config
(apart from ``threads`` and ``device``, which do not change the maths) or of a dataset with
another SHA-256 (see :func:`~offripp.data.sequences.dataset_sha256`) is refused with
:class:`ResumeError`; a finished model is refused unless ``overwrite``.

In-progress copies. Machines and ignored files may vanish between sessions. With
``FitOptions.in_progress_dir`` (``offripp train --in-progress DIR``, e.g.
``models/in-progress/NAME``) every checkpoint is also copied there with the config and the
log, ready to be committed; a later run whose folder is gone resumes from that copy, and the
copy is removed when the training finishes.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import math
import os
import random
import signal
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm.auto import tqdm

from offripp.config import ConfigBase
from offripp.data.sequences import EpisodeSequence
from offripp.io import atomic_write_bytes, exclusive_folder
from offripp.nets.batch import SequenceBatch, episode_groups, make_sequence_batch
from offripp.nets.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, training_finished
from offripp.parallel import tune_malloc

# The episodes of one epoch, in training order: a pure function of the epoch number (the
# resume re-creates an epoch's order from it).
EpisodeSource = Callable[[int], Iterable[EpisodeSequence]]

RUN_FILES = ("model.pt", "config.json", "log.csv")  # what an in-progress copy holds
TRAINING_STATE_VERSION = 1
# Config fields that change speed only; a resume may change them.
SPEED_ONLY_FIELDS = frozenset({"threads", "device"})


class ResumeError(ValueError):
    """An unfinished run cannot be continued as asked (another algorithm, config or dataset)."""


class TrainingStopped(SystemExit):
    """Training stopped by a signal after writing its checkpoint (exit status 128 + signal)."""


@dataclass
class FitOptions:
    """How :func:`fit` runs; nothing here changes the trained model."""

    checkpoint_every_s: float = 600.0  # seconds of training between checkpoints
    checkpoint_every_steps: int | None = None  # also checkpoint after every this many updates
    # Keep the weights after every this many updates as RUN/snapshots/stepNNNNNNN.pt (for picking
    # one on held-out instances: one run's models can differ a lot from update to update).
    snapshot_every_steps: int | None = None
    progress: bool = True
    overwrite: bool = False  # replace a finished model (or start an unfinished run afresh)
    in_progress_dir: Path | None = None  # also copy every checkpoint here (see the module docs)
    tensorboard: bool = False  # also log to RUN/tensorboard (needs the tensorboard package)
    # Accumulate each update's gradient over micro-batches of whole episodes of about this many
    # decisions (1: one episode each; None or 0: the whole batch at once). The same gradient up
    # to float32 rounding, but an episode's activations (~85 rows x 402 nodes x 128) stay in
    # the CPU's caches where a whole 256-decision batch's do not: 1.3-1.4x the transitions/s of
    # BC and OffRIPP steps on an AVX2 EPYC core (docs/algorithms.md, "Speed").
    micro_batch_transitions: int | None = 1

    def __post_init__(self) -> None:
        if self.snapshot_every_steps is not None and self.snapshot_every_steps < 1:
            raise ValueError(f"snapshots every {self.snapshot_every_steps} updates: give N >= 1 "
                             "(--snapshot-every-steps)")


@dataclass
class Progress:
    """Where the training stands when an update starts."""

    step: int  # updates done before this one
    seen: int  # transitions trained on before this batch
    budget: int  # transitions of the whole training
    epoch: int


# ----------------------------------------------------------------------------- processes
@dataclass
class Parallel:
    """This process among ``world`` data-parallel processes, and its device."""

    world: int
    rank: int
    device: torch.device
    owns_group: bool  # the process group was initialised here (destroyed at the end)

    @property
    def writer(self) -> bool:
        """Rank 0 alone writes the run folder."""
        return self.rank == 0

    def batches(self, group: Sequence[EpisodeSequence],
                micro_transitions: int | None = None) -> tuple[list[SequenceBatch], float | None]:
        """This process's share of a group of episodes (see :func:`rank_share`) as batches on
        its device, and the normalizer of their losses.

        ``micro_transitions``: the share is cut into micro-batches of whole episodes of about
        this many decisions (see :attr:`FitOptions.micro_batch_transitions`), whose
        gradients the update accumulates; the normalizer is then the group's decision count
        (divided by the world size), so the accumulated gradient is that of the group's mean
        loss. One process with one batch: normalizer None (plain means)."""
        if self.world == 1:
            share, normalizer = list(group), None
        else:
            share, normalizer = rank_share(group, self.rank, self.world)
        parts = list(episode_groups(share, micro_transitions)) if micro_transitions else [share]
        if len(parts) > 1 and normalizer is None:
            normalizer = float(sum(len(episode.actions) for episode in group))
        return [make_sequence_batch(part).to(self.device) for part in parts], normalizer

    def accumulate(self, model: nn.Module, count: int, index: int):
        """The context for backward ``index`` of ``count`` accumulated ones: under DDP all but
        the last skip the gradient all-reduce (``no_sync``), so it runs once per update."""
        if self.world > 1 and index < count - 1:
            return model.no_sync()
        return contextlib.nullcontext()

    def wrap(self, module: nn.Module) -> nn.Module:
        """``module`` under DistributedDataParallel when there are several processes."""
        if self.world == 1:
            return module
        from torch.nn.parallel import DistributedDataParallel

        # find_unused_parameters: a head can sit out a phase (OffRIPP's Q head in pre-training).
        return DistributedDataParallel(module, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                                       find_unused_parameters=True)

    def mean(self, values: dict[str, torch.Tensor | float]) -> dict[str, float]:
        """The whole batch's value of each normalised loss: under DDP the sum over the
        processes divided by the world size (see :func:`rank_share`); NaN stays NaN."""
        names = list(values)
        stacked = torch.stack([torch.as_tensor(values[name], dtype=torch.float32, device=self.device).detach()
                               for name in names])
        if self.world > 1:
            dist.all_reduce(stacked)
            stacked = stacked / self.world
        return dict(zip(names, stacked.tolist()))


def rank_shares(group: Sequence[EpisodeSequence], world: int) -> list[list[EpisodeSequence]]:
    """The episodes of ``group`` split among ``world`` processes, longest first, each to the
    process with the fewest decisions so far (ties: the lower rank), so that every process
    does about the same work per update (greedy longest-processing-time scheduling; the
    round-robin split ``group[rank::world]`` can leave one process with far more decisions
    than its peer, which then waits for it at every update). Each share keeps the
    group's order. Only the lengths are used: lazy sequences are not rebuilt."""
    loads = [0] * world
    owner = [0] * len(group)
    for i in sorted(range(len(group)), key=lambda i: -len(group[i].actions)):  # stable: ties in group order
        rank = loads.index(min(loads))
        owner[i] = rank
        loads[rank] += len(group[i].actions)
    return [[episode for episode, r in zip(group, owner) if r == rank] for rank in range(world)]


def rank_share(group: Sequence[EpisodeSequence], rank: int, world: int) -> tuple[list[EpisodeSequence], float]:
    """The episodes of ``group`` that process ``rank`` of ``world`` trains on (see
    :func:`rank_shares`) and the ``normalizer`` of its losses: (real decisions of the whole
    group) / world, so that the average DDP takes of the processes' gradients is the
    gradient of the whole batch's mean. A process left without an episode (fewer episodes
    than processes) takes the group's shortest one with normalizer ``inf``: zero losses and
    gradients, but the same parameters used as its peers'. Only the returned episodes need
    rebuilding."""
    share = rank_shares(group, world)[rank]
    if not share:
        return [min(group, key=lambda episode: len(episode.actions))], math.inf
    return share, sum(len(episode.actions) for episode in group) / world


def start_parallel(device: str) -> Parallel:
    """Join the data-parallel processes if launched by ``torchrun`` (``WORLD_SIZE`` > 1, or a
    process group already initialised): backend "nccl" on CUDA, else "gloo"."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("the config's device is 'cuda' but CUDA is not available")
        where = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0") or 0))
        torch.cuda.set_device(where)
    else:
        where = torch.device("cpu")
    initialised = dist.is_available() and dist.is_initialized()
    if world <= 1 and not (initialised and dist.get_world_size() > 1):
        return Parallel(1, 0, where, False)
    if not dist.is_available():
        raise RuntimeError(f"WORLD_SIZE={world} but this torch build has no torch.distributed")
    if not initialised:
        dist.init_process_group("nccl" if where.type == "cuda" else "gloo")
    return Parallel(dist.get_world_size(), dist.get_rank(), where, not initialised)


# ----------------------------------------------------------------------------- algorithms
class OfflineAlgorithm:
    """What one offline algorithm supplies to :func:`fit`. Subclasses set the class
    attributes and implement the four methods; ``self.config`` is their config."""

    name: str = ""  # written to checkpoints as "algo"
    counter_column: str = "step"  # the log column (and checkpoint key) counting updates
    metrics: tuple[str, ...] = ()  # log columns of the values ``update`` returns
    supports_ddp: bool = True
    micro_batches: bool = True  # whether update accumulates gradients over micro-batches

    def __init__(self, config: ConfigBase) -> None:
        self.config = config
        # Set by fit before build: whether a checkpoint's weights will replace the built ones
        # (so build may skip loading starting weights, e.g. BC's init_from).
        self.resuming = False

    @property
    def batch_transitions(self) -> int:
        """Episodes are added to a batch until it holds this many decisions."""
        return int(self.config.batch_transitions)

    @property
    def device(self) -> str:
        return str(getattr(self.config, "device", "cpu"))

    def build(self, parallel: Parallel) -> None:
        """Create the networks and optimizers on ``parallel.device`` (the torch RNG is seeded)."""
        raise NotImplementedError

    def network(self) -> nn.Module:
        """The network that is deployed; its weights are the checkpoint's ``model``, its
        ``architecture`` attribute the checkpoint's architecture."""
        raise NotImplementedError

    def update(self, batches: list[SequenceBatch], normalizer: float | None, progress: Progress) -> dict[str, Any]:
        """One update on ``batches`` (this process's share of the episodes, in micro-batches
        unless :attr:`micro_batches` is False); returns the log values of :attr:`metrics` for
        the whole batch."""
        raise NotImplementedError

    def training_state(self) -> dict[str, Any]:
        """Everything beyond the deployed weights that the next update depends on."""
        raise NotImplementedError

    def load_training_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError


# ----------------------------------------------------------------------------- RNG state
def rng_states() -> dict[str, Any]:
    """Every global RNG's state, in types that ``torch.load(weights_only=True)`` reads."""
    numpy_state = np.random.get_state(legacy=False)
    states: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {"bit_generator": numpy_state["bit_generator"],
                  "key": torch.from_numpy(numpy_state["state"]["key"].astype(np.int64)),
                  "pos": int(numpy_state["state"]["pos"]), "has_gauss": int(numpy_state["has_gauss"]),
                  "gauss": float(numpy_state["gauss"])},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict[str, Any]) -> None:
    """Restore what :func:`rng_states` recorded."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    saved = states["numpy"]
    np.random.set_state({"bit_generator": saved["bit_generator"],
                         "state": {"key": saved["key"].numpy().astype(np.uint32), "pos": saved["pos"]},
                         "has_gauss": saved["has_gauss"], "gauss": saved["gauss"]})
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's global RNGs (torch's as every earlier offripp
    version did, so the initial weights are unchanged)."""
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


# ----------------------------------------------------------------------------- the loop
@dataclass
class _Position:
    epoch: int = 0
    episodes_done: int = 0  # of this epoch, in its training order
    step: int = 0
    seen: int = 0
    wall_s: float = 0.0


def fit(algorithm: OfflineAlgorithm, episodes_per_epoch: EpisodeSource, run_dir: str | Path, num_transitions: int,
        passes: float, metadata: dict[str, Any] | None = None, options: FitOptions | None = None) -> Path:
    """Train ``algorithm`` for ``passes`` passes over ``num_transitions`` transitions of
    ``episodes_per_epoch(epoch)``; write the run folder (see the module docs) and return the
    path of its ``model.pt``. ``metadata`` (the dataset's path, task, size and ``sha256``) is
    written to the checkpoint as ``dataset``; its ``sha256`` is checked on resume.

    Under ``torchrun`` every process iterates the same episodes and groups them into the
    same batches (by length alone), trains on its share and returns the same path once rank
    0 has written the model; the result equals one process's up to floating-point
    reduction order.
    """
    options = options or FitOptions()
    config = algorithm.config
    config.validate()
    tune_malloc()  # a step's 1-30 MB activations: see offripp.parallel.tune_malloc
    if config.threads:
        torch.set_num_threads(config.threads)
    parallel = start_parallel(algorithm.device)
    try:
        if parallel.world > 1 and not algorithm.supports_ddp:
            raise RuntimeError(f"{algorithm.name} does not support data-parallel training (WORLD_SIZE > 1)")
        # rank 0 alone writes the run folder, so it alone holds it
        with exclusive_folder(run_dir, "trains into") if parallel.writer else contextlib.nullcontext():
            path = _fit(algorithm, episodes_per_epoch, Path(run_dir), num_transitions, passes, metadata or {},
                        options, parallel)
        if parallel.world > 1:
            dist.barrier()
        return path
    finally:
        if parallel.owns_group:
            dist.destroy_process_group()


def _fit(algorithm: OfflineAlgorithm, episodes_per_epoch: EpisodeSource, run: Path, num_transitions: int,
         passes: float, metadata: dict[str, Any], options: FitOptions, parallel: Parallel) -> Path:
    config = algorithm.config
    if parallel.writer and options.in_progress_dir is not None:
        restore_in_progress(Path(options.in_progress_dir), run)
    if parallel.world > 1:
        dist.barrier()  # every process reads the restored checkpoint
    saved = _resumable_checkpoint(algorithm, run, passes, metadata, options)
    seed_everything(config.seed)
    algorithm.resuming = saved is not None
    algorithm.build(parallel)
    position = _Position()
    if saved is not None:
        training = saved["training"]
        algorithm.network().load_state_dict(saved["model"])
        algorithm.load_training_state(training["state"])
        set_rng_states(training["rng"])
        position = _Position(int(training["epoch"]), int(training["episodes_done"]), int(saved["steps"]),
                             int(saved["transitions"]), float(saved["wall_s"]))
    log = _RunLog(run / "log.csv", [algorithm.counter_column, "epoch", *algorithm.metrics, "transitions", "wall_s"],
                  parallel.writer, options.tensorboard)
    if parallel.writer:
        run.mkdir(parents=True, exist_ok=True)
        config.save(run / "config.json")
        log.open(resume_after=position.step if saved is not None else None)
        _drop_stale_snapshots(run, position.step)

    budget = int(math.ceil(passes * num_transitions))
    started = time.perf_counter() - position.wall_s
    last_checkpoint = time.monotonic()
    stop = _StopSignal(parallel.world == 1)

    def checkpoint(epoch: int, episodes_done: int) -> None:
        nonlocal last_checkpoint
        last_checkpoint = time.monotonic()
        if parallel.writer:
            _save(algorithm, run, passes, metadata, _Position(epoch, episodes_done, position.step, position.seen,
                                                      time.perf_counter() - started), options.in_progress_dir)

    bar = tqdm(total=budget, initial=min(position.seen, budget), desc=algorithm.name, unit="tr",
               disable=not (options.progress and parallel.writer))
    try:
        with stop:
            while position.seen < budget:
                episodes = _skip(iter(episodes_per_epoch(position.epoch)), position.episodes_done, position.epoch)
                for group in episode_groups(episodes, algorithm.batch_transitions):
                    batches, normalizer = parallel.batches(
                        group, options.micro_batch_transitions if algorithm.micro_batches else None)
                    values = algorithm.update(batches, normalizer,
                                              Progress(position.step, position.seen, budget, position.epoch))
                    transitions = sum(len(episode.actions) for episode in group)
                    position.step += 1
                    position.seen += transitions
                    position.episodes_done += len(group)
                    bar.update(transitions)
                    log.write({algorithm.counter_column: position.step, "epoch": position.epoch, **values,
                               "transitions": position.seen, "wall_s": time.perf_counter() - started})
                    if options.snapshot_every_steps and position.step % options.snapshot_every_steps == 0 \
                            and parallel.writer:
                        _save_snapshot(algorithm, run, passes, metadata,
                                       dataclasses.replace(position, wall_s=time.perf_counter() - started))
                    if position.seen >= budget:
                        break
                    if stop.requested:
                        checkpoint(position.epoch, position.episodes_done)
                        raise TrainingStopped(128 + stop.requested)
                    if ((options.checkpoint_every_steps and position.step % options.checkpoint_every_steps == 0)
                            or time.monotonic() - last_checkpoint >= options.checkpoint_every_s):
                        checkpoint(position.epoch, position.episodes_done)
                else:
                    position.epoch += 1
                    position.episodes_done = 0
                    if position.seen < budget:  # an epoch checkpoint
                        checkpoint(position.epoch, 0)
    finally:
        bar.close()
        log.close()
    path = run / "model.pt"
    if parallel.writer:
        _save(algorithm, run, passes, metadata, dataclasses.replace(position, wall_s=time.perf_counter() - started),
              options.in_progress_dir, complete=True)
    return path


def _skip(episodes: Iterator[EpisodeSequence], count: int, epoch: int) -> Iterator[EpisodeSequence]:
    """``episodes`` without its first ``count`` (trained on before the checkpoint)."""
    for done in range(count):
        try:
            next(episodes)
        except StopIteration:
            raise ResumeError(f"the checkpoint stands at episode {count} of epoch {epoch}, but the data of that "
                              f"epoch has only {done} episodes") from None
    return episodes


def _model_payload(algorithm: OfflineAlgorithm, passes: float, metadata: dict[str, Any], position: _Position,
                   complete: bool) -> dict[str, Any]:
    """The weights and what they came from, as every model file of a run holds them."""
    net = algorithm.network()
    return {"architecture": net.architecture, "model": {name: value.detach().cpu() for name, value in
                                                        net.state_dict().items()},
            "algo": algorithm.name, "config": algorithm.config.to_dict(), "steps": position.step,
            algorithm.counter_column + "s": position.step, "transitions": position.seen, "wall_s": position.wall_s,
            "passes": passes, "dataset": metadata, "complete": complete}


def _save(algorithm: OfflineAlgorithm, run: Path, passes: float, metadata: dict[str, Any], position: _Position,
          in_progress_dir: Path | None, complete: bool = False) -> Path:
    """Write ``run/model.pt``: the finished model (``complete``) or a resumable checkpoint,
    copied to ``in_progress_dir`` (removed there once the training is complete)."""
    payload = _model_payload(algorithm, passes, metadata, position, complete)
    if not complete:
        payload["training"] = {"version": TRAINING_STATE_VERSION, "epoch": position.epoch,
                               "episodes_done": position.episodes_done, "state": algorithm.training_state(),
                               "rng": rng_states()}
    path = save_checkpoint(payload, run / "model.pt")
    if in_progress_dir is not None:
        in_progress_dir = Path(in_progress_dir)
        if complete:
            remove_in_progress(in_progress_dir)
        else:
            for name in RUN_FILES:
                if (run / name).is_file():
                    atomic_write_bytes(in_progress_dir / name, (run / name).read_bytes())
    return path


def _save_snapshot(algorithm: OfflineAlgorithm, run: Path, passes: float, metadata: dict[str, Any],
                   position: _Position) -> Path:
    """Write ``run/snapshots/step{steps:07d}.pt``: the weights after ``position.step`` updates
    in the finished model's format, but ``complete: False`` (it is not the end of the training)
    and ``snapshot: True`` (so planners load it without the unfinished-training warning).
    A resumed run writes the same snapshots again, with the same weights."""
    payload = _model_payload(algorithm, passes, metadata, position, complete=False)
    payload["snapshot"] = True
    return save_checkpoint(payload, run / "snapshots" / f"step{position.step:07d}.pt")


def _drop_stale_snapshots(run: Path, after_step: int) -> None:
    """Remove the snapshots past ``after_step`` (all of them for a fresh start): they belong to
    an earlier training of this folder, or to updates a resume is about to redo, and must not
    be picked as this training's."""
    for snapshot in (run / "snapshots").glob("step*.pt"):
        step = snapshot.stem[len("step"):]
        if not step.isdigit() or int(step) > after_step:
            snapshot.unlink()


def restore_in_progress(folder: Path, run: Path) -> bool:
    """Copy an in-progress copy back into ``run`` when the run folder has no model (it is
    gone: another machine, a clean checkout); returns whether it did."""
    if (run / "model.pt").exists() or not (folder / "model.pt").is_file():
        return False
    for name in RUN_FILES:
        if (folder / name).is_file():
            atomic_write_bytes(run / name, (folder / name).read_bytes())
    return True


def remove_in_progress(folder: Path) -> None:
    """Remove an in-progress copy (only the files this module writes there, then the folder
    if that leaves it empty)."""
    for name in RUN_FILES:
        (folder / name).unlink(missing_ok=True)
    try:
        folder.rmdir()
    except OSError:
        pass


def differing_fields(saved: dict[str, Any], config: ConfigBase) -> list[str]:
    """Fields of ``config`` whose value differs from the saved config's, apart from those
    that only change speed (a saved config lacking a newer field counts its default)."""
    current = config.to_dict()
    defaults = type(config)().to_dict()
    saved = type(config).current_keys(saved)
    return sorted(name for name, value in current.items()
                  if name not in SPEED_ONLY_FIELDS and _plain(saved.get(name, defaults[name])) != _plain(value))


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _resumable_checkpoint(algorithm: OfflineAlgorithm, run: Path, passes: float, metadata: dict[str, Any],
                          options: FitOptions) -> dict[str, Any] | None:
    """The checkpoint this training continues from, or None to start afresh; raises when
    the run folder holds a finished model (without ``overwrite``) or a checkpoint that does
    not fit this training."""
    model = run / "model.pt"
    if not model.exists():
        return None
    try:
        payload = load_checkpoint(model)
    except CheckpointError:
        if options.overwrite:
            return None
        raise
    if training_finished(payload):
        if options.overwrite:
            return None
        raise ValueError(f"{run} already holds a trained model ({model}); choose another run folder, "
                         "delete it, or overwrite it on purpose (--overwrite, overwrite=True)")
    if options.overwrite:
        return None
    if "training" not in payload:
        warnings.warn(f"{model} is an epoch checkpoint without training state (written by an older offripp); "
                      "training again from the start", UserWarning, stacklevel=4)
        return None
    if payload.get("algo") != algorithm.name:
        raise ResumeError(f"{model} is an unfinished {payload.get('algo')} training, not {algorithm.name}; "
                          "use another run folder, or --overwrite to start this one afresh")
    changed = differing_fields(payload.get("config", {}), algorithm.config)
    if changed:
        raise ResumeError(f"{model} is an unfinished training with another config (differs in "
                          f"{', '.join(changed)}); resume it with the same settings (offripp train --resume "
                          f"{run}), or --overwrite to start afresh")
    if float(payload.get("passes", passes)) != float(passes):
        raise ResumeError(f"{model} is an unfinished training of {payload['passes']} passes over the data, not "
                          f"{passes}; resume it with the same settings, or --overwrite to start afresh")
    saved_sha, sha = payload.get("dataset", {}).get("sha256"), metadata.get("sha256")
    if saved_sha and sha and saved_sha != sha:
        raise ResumeError(f"{model} was trained on a dataset with SHA-256 {saved_sha}, but "
                          f"{metadata.get('path', 'this dataset')} has {sha}; rebuild the dataset with its "
                          "collection command (the shards are byte-identical where torch runs the same CPU "
                          "kernels: a network behaviour's stored probabilities differ in their last bits between "
                          "AVX2 and AVX-512 machines, docs/datasets.md), or --overwrite to start afresh")
    if int(payload["training"].get("version", 0)) != TRAINING_STATE_VERSION:
        raise ResumeError(f"{model}: training state version {payload['training'].get('version')} is not "
                          f"{TRAINING_STATE_VERSION}")
    return payload


class _RunLog:
    """``log.csv`` (and optionally TensorBoard) of rank 0; rows are flushed as written."""

    def __init__(self, path: Path, columns: list[str], enabled: bool, tensorboard: bool) -> None:
        self.path, self.columns, self.enabled = path, columns, enabled
        self.handle = None
        self.writer: csv.DictWriter | None = None
        self.board = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter  # optional dependency
            except ImportError:
                raise RuntimeError("TensorBoard logging needs the tensorboard package (pip install tensorboard)") \
                    from None
            self.board = SummaryWriter(str(path.parent / "tensorboard"))

    def open(self, resume_after: int | None) -> None:
        """Start the log, or (``resume_after``: the checkpoint's update count) keep its rows
        up to the checkpoint and append after them; rows of updates that were done after the
        checkpoint and are done again now are dropped, so no update is logged twice."""
        if resume_after is not None and self.path.is_file():
            with self.path.open(newline="") as handle:
                rows = [row for row in csv.DictReader(handle)
                        if int(row.get(self.columns[0]) or 0) <= resume_after]
            self._rewrite(rows)
        else:
            self._rewrite([])
        self.handle = self.path.open("a", newline="")
        self.writer = csv.DictWriter(self.handle, fieldnames=self.columns)

    def _rewrite(self, rows: list[dict[str, str]]) -> None:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self.columns)
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_bytes(self.path, buffer.getvalue().encode())

    def write(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.writer.writerow(row)
        self.handle.flush()  # the log is readable while training runs
        if self.board is not None:
            step = int(row[self.columns[0]])
            for name, value in row.items():
                if name not in (self.columns[0], "epoch") and isinstance(value, (int, float)):
                    self.board.add_scalar(name, value, step)

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()
            self.handle = None
        if self.board is not None:
            self.board.close()


class _StopSignal:
    """While active (one process only), SIGTERM and SIGINT set :attr:`requested` instead of
    killing the process, so the loop can write a checkpoint at the next update boundary."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.requested = 0
        self.previous: dict[int, Any] = {}

    def __enter__(self) -> "_StopSignal":
        if self.enabled:
            try:
                for sig in self.SIGNALS:
                    self.previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: signals stay as they are
                self.previous.clear()
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = signum

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        self.previous.clear()
