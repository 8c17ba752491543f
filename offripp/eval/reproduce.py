"""Reproduce the paper's Tables I and II: datasets -> offline training -> one evaluation.

``offripp reproduce table1 --preset quick|paper --out DIR`` (light intensity, final Tr(P));
``offripp reproduce table2 ...`` the same pipeline on the 3D fruit task (``ReproduceConfig.task``
"fruit3d"; detection rate, higher is better; no solver rows, as in the paper's Table II):

1. collect (or reuse) one dataset per behaviour into ``DIR/datasets/<behaviour>``;
2. train OffRIPP, BC and offline PPO on each into ``DIR/runs/<behaviour>/<algo>`` (with
   several training seeds, ``<algo>_seed<S>`` for the seeds other than the config's);
3. evaluate every trained model, the behaviour itself, greedy planning and RAOr on the same
   seeded instances at every budget (``DIR/eval``);
4. write ``DIR/table1.md`` and ``DIR/table1.csv`` in the paper's layout (mean ± std of final
   Tr(P)); for fruit3d ``DIR/table2.md`` / ``.csv`` (detection rate in % of the fruit voxels,
   and in % of N, the paper's denominator).

Every step is skipped when its artifact is complete, so a killed reproduction continues
where it stopped (collection itself resumes shard by shard). Each artifact's config is saved
beside it.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterator, Sequence

import torch
from tqdm.auto import tqdm

from offripp.algos import ALGORITHMS, algorithm, offline_config, train_offline
from offripp.algos.bc import BCConfig, bc_preset
from offripp.algos.offripp import OffRIPPConfig, offripp_preset, train_offripp
from offripp.algos.trainer import FitOptions
from offripp.collect import behaviour_samples, behaviour_specs, collect, resolve_behaviour
from offripp.config import (LEGACY_FIELD_ORDER, REFERENCE_FIELD_ORDER, TASKS, CollectConfig, ConfigBase, ConfigError,
                            EvalConfig, Fruit3DConfig, LightConfig)
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import dataset_sequences
from offripp.eval.anchors import PUBLISHED_PLANNING_TIME_S, paper_table_cell
from offripp.eval.paired import PAIRED_METRICS, PairedMetric, pair_in_run, summarise_pairs
from offripp.eval.plots import plot_datasize, plot_frontier, plot_table_vs_paper
from offripp.eval.results import mean_std, read_results_csv
from offripp.eval.runner import evaluate
from offripp.eval.tables import pool_seeds
from offripp.io import atomic_write_bytes
from offripp.nets.checkpoint import CheckpointError, load_checkpoint, training_finished
from offripp.parallel import blas_controller, run_tasks
from offripp.planners import weights_digests, weights_path

ALGOS = tuple(ALGORITHMS)
BEHAVIOUR_ROW_NAME = "Behavior Policy (Dataset)"
# Where a dataset's behaviour samples its moves (fruit3d's snapshots), the models of the
# algorithms that have a policy to sample (AlgorithmSpec.sampled_planner: BC, offline PPO) also
# play sampling, in a row of their own: "ALGO-sampled", named by sampled_row_name (the paper
# does not say how its 3D policies were deployed).
SAMPLED_ROW_SUFFIX = "-sampled"
# The paper's row order within a dataset block, after the behaviour's row.
TABLE_ROW_ORDER = ("ppo-offline", "bc", "offripp")


def _learned_row_order() -> list[str]:
    """Every registered algorithm in table order: the paper's rows, then any other (read at
    call time, so an algorithm registered later gets its row too)."""
    return [*TABLE_ROW_ORDER, *(algo for algo in ALGORITHMS if algo not in TABLE_ROW_ORDER)]


@dataclass
class ReproduceConfig(ConfigBase):
    """Scale of a Table I (``task`` "light") or Table II ("fruit3d") reproduction. ``offripp``
    and ``bc`` are the training configs of the two (their ``seed``, ``threads`` and ``task``
    are replaced by this config's); offline PPO uses the task's PPO recipe ("reference" on
    light, "fruit3d" on fruit3d) for ``ppo_offline_passes`` passes over the data: its
    recipe's 8 PPO epochs per batch make a pass about 5 times as costly as BC's (measured on
    the paper-scale expert data), so the paper preset gives it an explicit budget, the first
    10% of one pass (the table's row says so). ``env`` configures light datasets and evaluation,
    ``fruit3d`` fruit3d ones (datasets at its training budgets, evaluation at ``budgets``);
    ``raor`` is a light-only row.

    Light instance versions: ``env.field_order`` is the draw order of the datasets' fields,
    ``eval_field_order`` that of the evaluation instances ("interleaved", the default of both:
    the reference's own test instances, paired with its published per-instance results).
    They may differ, e.g. training data collected in offripp's earlier order ("blocked") evaluated on
    the reference's instances. A saved config without ``eval_field_order`` predates it and
    evaluated on blocked instances."""

    behaviours: list[str] = field(default_factory=lambda: ["expert", "medium", "greedy"])
    algos: list[str] = field(default_factory=lambda: list(ALGOS))  # rows to train: offripp, bc, ppo-offline
    dataset_episodes: int = 18500
    episodes_per_shard: int = 100
    env: LightConfig = field(default_factory=LightConfig)
    eval_field_order: str = REFERENCE_FIELD_ORDER
    offripp: OffRIPPConfig = field(default_factory=OffRIPPConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    eval_episodes: int = 50
    budgets: list[float] = field(default_factory=lambda: [6.0, 8.0, 10.0])
    raor: str = "raor"
    # Further RAOr settings as rows of their own, e.g. the one whose planning time is nearest
    # the paper's RAOr (6.11 s per trajectory; `offripp reproduce frontier` measures them).
    raor_extra: list[str] = field(default_factory=list)
    seed: int = 0
    # Training seeds of the learned rows (network initialisation, episode order); empty = [seed].
    # Datasets and evaluation instances always use ``seed``.
    training_seeds: list[int] = field(default_factory=list)
    threads: int = 1
    workers: int = 0
    task: str = "light"
    fruit3d: Fruit3DConfig = field(default_factory=Fruit3DConfig)
    # Offline PPO's passes over the data (< 1: the first part of one epoch's episode order).
    ppo_offline_passes: float = 1.0

    LEGACY_VALUES: ClassVar[dict[str, Any]] = {"eval_field_order": LEGACY_FIELD_ORDER}

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"ReproduceConfig.task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.eval_field_order not in ("interleaved", "blocked"):
            raise ConfigError("ReproduceConfig.eval_field_order must be 'interleaved' or 'blocked', "
                              f"got {self.eval_field_order!r}")
        if len(set(self.training_seeds)) != len(self.training_seeds):
            raise ConfigError(f"ReproduceConfig.training_seeds has duplicates: {self.training_seeds}")
        if not self.behaviours:
            raise ConfigError("ReproduceConfig.behaviours must name at least one behaviour")
        unknown = [algo for algo in self.algos if algo not in ALGOS]
        if unknown or not self.algos:
            raise ConfigError(f"ReproduceConfig.algos must be a non-empty subset of {', '.join(ALGOS)}; "
                              f"got {self.algos}")
        if not (math.isfinite(self.ppo_offline_passes) and self.ppo_offline_passes > 0):
            raise ConfigError(f"ReproduceConfig.ppo_offline_passes must be a positive number, "
                              f"got {self.ppo_offline_passes}")
        if self.dataset_episodes < 1 or self.eval_episodes < 1:
            raise ConfigError("ReproduceConfig.dataset_episodes and eval_episodes must be >= 1")
        self.env.validate()
        self.fruit3d.validate()
        self.offripp.validate()
        self.bc.validate()

    @property
    def table_name(self) -> str:
        """The paper's table this reproduces: "table1" (light) or "table2" (fruit3d)."""
        return PAPER_TABLES[self.task].name

    def eval_config(self, methods: list[str], **changes: Any) -> EvalConfig:
        """The evaluation of ``methods`` on this reproduction's instances (its task's env)."""
        return EvalConfig(methods=methods, budgets=list(self.budgets), episodes=self.eval_episodes, seed=self.seed,
                          env=self.eval_env(), workers=self.workers, pictures=False, task=self.task,
                          fruit3d=self.fruit3d).replace(**changes)

    def eval_env(self, env: LightConfig | None = None) -> LightConfig:
        """The light env of the evaluations: ``env`` (default the datasets' env) with the
        evaluation instances' field order."""
        return (env or self.env).replace(field_order=self.eval_field_order)

    def seeds(self) -> list[int]:
        """The training seeds of the learned rows."""
        return list(self.training_seeds) or [self.seed]

    def run_name(self, algo: str, seed: int) -> str:
        """Folder name of one trained model: the plain name (an algo, or a study's setting such
        as ``offripp_n500``) for the config's own seed, so single-seed runs stay reusable, and
        ``<name>_seed<S>`` for the others."""
        return algo if seed == self.seed else f"{algo}_seed{seed}"

    def split_run_name(self, name: str) -> tuple[str, int | None]:
        """The inverse of :meth:`run_name`: (algo, training seed), or (name, None) for a
        table row that is not a trained model (behaviour, solvers)."""
        algo, _, seed = name.partition("_seed")
        if algo not in ALGOS:
            return name, None
        return algo, int(seed) if seed else self.seed

    def algo_config(self, algo: str, **changes: Any) -> ConfigBase:
        """The training config of ``algo`` in this reproduction, with ``changes``: its section of
        this config (the field named after it: ``offripp``, ``bc``), else its default preset on
        the task (offline PPO: the task's PPO recipe), with this reproduction's seed, threads and
        task."""
        section = getattr(self, algo, None)
        base = section if isinstance(section, algorithm(algo).config_class) else offline_config(algo, task=self.task)
        return base.replace(seed=self.seed, threads=self.threads, task=self.task, **changes)


REPRODUCE_PRESETS: dict[str, ReproduceConfig] = {
    # 2 CPU cores: 100-node graphs, 300-episode datasets, 10 instances per budget; all three
    # datasets of the paper.
    "quick": ReproduceConfig(dataset_episodes=300, episodes_per_shard=50,
                             env=LightConfig(num_nodes=100), offripp=offripp_preset("quick"), bc=bc_preset("quick"),
                             eval_episodes=10, raor="raor:iterations=2"),
    # The paper's scale. Offline PPO, the paper's failing baseline, gets 10% of one pass: its
    # first 10% of the expert data took 1.6 h on one core, so a full pass would take ~16 h per
    # dataset (8 PPO epochs per batch).
    "paper": ReproduceConfig(ppo_offline_passes=0.1),
}

TABLE2_PRESETS: dict[str, ReproduceConfig] = {
    # 2 CPU cores: the 15^3 x 4 lattice for datasets and evaluation, 100-episode datasets, 10
    # instances per budget.
    "quick": ReproduceConfig(task="fruit3d", dataset_episodes=100, episodes_per_shard=25,
                             fruit3d=Fruit3DConfig(lattice_size=15), offripp=offripp_preset("quick"),
                             bc=bc_preset("quick"), eval_episodes=10),
    # The paper: 18,500-episode datasets on the reference's lattice 50, 50 instances per budget.
    # Offline PPO as in Table I's paper preset, the first 10% of one pass (a full pass: about
    # 4 CPU-hours per dataset, scripts/table2_campaign.sh).
    "paper": ReproduceConfig(task="fruit3d", ppo_offline_passes=0.1),
}


def _light_instances_note(config: ReproduceConfig) -> str:
    return (" Instances: the reference's own test instances (fields in the interleaved order)."
            if config.eval_field_order == "interleaved" else
            " Instances: offripp's earlier ones (fields in the blocked order), not the reference's.")


@dataclass(frozen=True)
class PaperTable:
    """The paper's table that a task's reproduction makes: its file name, presets, whether
    it has the non-learning solver rows, how its scale and instances are described, and the
    y axis of its picture beside the paper's (``TABLE.png``)."""

    name: str
    presets: dict[str, ReproduceConfig]
    solver_rows: bool
    scale: Callable[[ReproduceConfig], str]
    instances_note: Callable[[ReproduceConfig], str]
    plot_label: str
    plot_log_y: bool
    # the metric the within-run paired table compares (paired.md); None: no paired table
    paired_metric: PairedMetric | None = None


PAPER_TABLES: dict[str, PaperTable] = {
    "light": PaperTable("table1", REPRODUCE_PRESETS, solver_rows=True,
                        scale=lambda config: f"{config.env.num_nodes}-node graphs",
                        instances_note=_light_instances_note,
                        plot_label="mean final Tr(P) (lower is better)", plot_log_y=True,
                        paired_metric=PAIRED_METRICS["cov_trace"]),
    "fruit3d": PaperTable("table2", TABLE2_PRESETS, solver_rows=False,
                          scale=lambda config: f"the {config.fruit3d.lattice_size}^3 x 4 lattice",
                          instances_note=lambda config: "",
                          plot_label="detection rate, % of N (higher is better)", plot_log_y=False,
                          # in % of N, as the cells beside the paper's
                          paired_metric=PAIRED_METRICS["detection_rate_reference"]),
}


def reproduce_preset(name: str, task: str = "light") -> ReproduceConfig:
    """A fresh copy of the named reproduction preset ("quick" or "paper") of Table I (task
    "light") or Table II ("fruit3d")."""
    presets = PAPER_TABLES[task].presets
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r}; choose from {', '.join(presets)}")
    return ReproduceConfig.from_dict(presets[name].to_dict())


# Fields that change how fast an artifact is made, not what it is.
_SPEED_ONLY_FIELDS = ("threads", "workers")


def _reusable(artifact: Path, config: ConfigBase) -> bool:
    """True when ``artifact`` exists and was made with ``config`` (its folder's config.json);
    False when it does not exist yet. An artifact made with another config raises
    ConfigError: resuming into it would silently mix two setups in one table."""
    if not artifact.exists():
        return False
    saved_path = artifact.parent / "config.json"
    try:
        saved = type(config).load(saved_path)
    except (OSError, ConfigError, ValueError) as err:
        raise ConfigError(f"{artifact} exists but its config {saved_path} does not load ({err}); "
                          "delete the folder to redo it, or use another --out") from None
    _require_same_config(artifact, saved, config)
    return True


def _trained(model: Path, config: ConfigBase, passes: float | None = None) -> bool:
    """True when ``model`` (a run's model.pt) is a finished training with ``config``, read from
    the checkpoint itself (the config.json beside it is rewritten when a training starts);
    False when there is none yet, or only the epoch checkpoint of a killed run (``complete``
    False), which is trained again rather than passed off as the model. A finished model of
    another config raises ConfigError."""
    if not model.exists():
        return False
    try:
        payload = load_checkpoint(model)
        saved = type(config).from_dict(dict(payload["config"]))
    except (CheckpointError, ConfigError, KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"{model} exists but is not a readable trained model ({err}); "
                          "delete the folder to redo it, or use another --out") from None
    if not training_finished(payload):
        return False
    _require_same_config(model, saved, config)
    if passes is not None and not math.isclose(float(payload.get("passes", passes)), passes):
        raise ConfigError(f"{model} was trained for {payload.get('passes')} passes over the data, this reproduction "
                          f"asks for {passes:g}; delete the folder to redo it, or use another --out")
    return True


def _require_same_config(artifact: Path, saved: ConfigBase, config: ConfigBase) -> None:
    """Raise ConfigError naming the fields in which ``saved`` and ``config`` differ, apart from
    the ones that only change speed."""
    saved_fields, wanted = saved.to_dict(), config.to_dict()
    for name in _SPEED_ONLY_FIELDS:
        saved_fields.pop(name, None)
        wanted.pop(name, None)
    if json.loads(json.dumps(saved_fields)) != json.loads(json.dumps(wanted)):
        changed = sorted(key for key in set(saved_fields) | set(wanted) if saved_fields.get(key) != wanted.get(key))
        raise ConfigError(f"{artifact} was made with a different config (differs in: {', '.join(changed)}); "
                          "delete the folder to redo it, or use another --out")


_WEIGHTS_RECORD = "weights.json"  # beside an evaluation's results: the evaluated methods' weights


def _evaluate_once(config: EvalConfig, eval_dir: Path, progress: bool) -> list[Any]:
    """The rows of ``config`` evaluated into ``eval_dir``: the saved ones when they were made
    with the same config and the same weights, otherwise a fresh evaluation.

    Method specs name weights by path, so the weights' SHA-256 is kept beside the results
    (``weights.json``). A spec whose path moved (the reproduction folder was moved) but whose
    weights are unchanged reuses the results; a spec whose path is the same but whose weights
    changed (a run deleted and trained again) is evaluated again instead of reusing stale rows.
    Any other difference is refused (see :func:`_reusable`)."""
    results, record = eval_dir / "results.csv", eval_dir / _WEIGHTS_RECORD
    weights = [weights_digests(method) for method in config.methods]
    if results.exists() and record.exists():
        try:
            saved = EvalConfig.load(eval_dir / "config.json")
        except (OSError, ConfigError, ValueError):
            saved = None
        if saved is None or _without_paths(saved.methods) != _without_paths(config.methods):
            _reusable(results, config)  # raises, naming what differs
        _reusable(results, config.replace(methods=saved.methods))  # every other field must match
        try:
            saved_weights = json.loads(record.read_text())
        except (OSError, ValueError):
            saved_weights = None  # damaged record: evaluate again
        if saved_weights == weights:  # the rows under the specs as given now (a moved path)
            rename = dict(zip(saved.methods, config.methods))
            return [dataclasses.replace(row, method=rename[row.method]) for row in read_results_csv(results)]
        warnings.warn(f"{eval_dir}: the weights of {', '.join(config.methods)} changed since it was "
                      "evaluated; evaluating again", stacklevel=2)
        results.unlink()
    elif _reusable(results, config):
        return read_results_csv(results)  # written before weights were recorded: paths must match
    # The record is written before the evaluation, and results.csv only at its end, so a
    # results.csv beside a record always holds the recorded weights' rows, whenever a kill came.
    results.unlink(missing_ok=True)
    atomic_write_bytes(record, json.dumps(weights, indent=1).encode())
    evaluate(config, out_dir=eval_dir, progress=progress)
    return read_results_csv(results)  # the rows as saved, whether evaluated now or earlier


def _without_paths(methods: list[str]) -> list[str]:
    """Method specs with their weights paths masked: the same methods wherever the weights lie."""
    return [method.replace(str(weights_path(method)), "<weights>") if weights_path(method) else method
            for method in methods]


def _passes(algo: str, config: ReproduceConfig) -> float | None:
    """The passes over the data a run of ``algo`` makes when its config does not say them
    (offline PPO, whose config's epochs are PPO epochs per batch); None for the others."""
    return config.ppo_offline_passes if algorithm(algo).passes_outside_config else None


def _train(algo: str, dataset_dir: Path, run_dir: Path, config: ReproduceConfig, progress: bool,
           in_progress: Path | None = None) -> Path:
    # reuse was decided by the caller, _train_all; the algo config carries this reproduction's
    # seed, which also orders the episodes
    options = FitOptions(progress=progress, in_progress_dir=in_progress)
    return train_offline(algo, dataset_dir, run_dir, config.algo_config(algo),
                         ppo_passes=_passes(algo, config) or 1.0, options=options)


def _train_all(trainings: list[tuple[str, Path, Path, ReproduceConfig]], workers: int, progress: bool,
               in_progress: Path | None = None) -> None:
    """Train every (algo, dataset, run folder, config with the training seed) not trained yet.
    Each training uses its config's threads, so with several ``workers`` (0 = one per core) the
    trainings run side by side in worker processes, one per core, each with a progress bar of
    its own turned off; the models are the same as when trained one after the other.
    ``in_progress``: every run also copies its checkpoints to ``in_progress/DATASET-RUN``
    (:class:`~offripp.algos.trainer.FitOptions`), a folder to commit, and resumes from it when
    its run folder is gone."""
    def copy_dir(run_dir: Path) -> Path | None:
        return None if in_progress is None else Path(in_progress) / f"{run_dir.parent.name}-{run_dir.name}"

    trainings = [t for t in trainings
                 if not _trained(t[2] / "model.pt", t[3].algo_config(t[0]), _passes(t[0], t[3]))]
    count = min(workers or os.cpu_count() or 1, len(trainings))
    if count <= 1:
        for algo, dataset_dir, run_dir, config in trainings:
            _train(algo, dataset_dir, run_dir, config, progress, copy_dir(run_dir))
        return
    tasks = [(algo, dataset_dir, run_dir, config, False, copy_dir(run_dir))
             for algo, dataset_dir, run_dir, config in trainings]
    with tqdm(total=len(tasks), desc=f"train ({count} processes)", unit="model", disable=not progress) as bar:
        for _ in run_tasks(_train, tasks, count):
            bar.update(1)


def _write_records(path: Path, records: list[dict[str, Any]], columns: list[str] | None = None) -> None:
    """A list of flat dicts as CSV (columns: the given ones, else the first record's keys)."""
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns or list(records[0]))
        writer.writeheader()
        writer.writerows(records)


def _method_spec(algo: str, run_dir: Path) -> str:
    return ALGORITHMS[algo].planner(run_dir)


def sampled_row_name(algo: str, config: ReproduceConfig) -> str:
    """The table row of ``algo``'s model deployed sampling, e.g. "BC, deployed sampling (not in
    the paper)" (with the share of a pass, as its arg-max row: :func:`_row_label`)."""
    return f"{_row_label(algo, config)}, deployed sampling (not in the paper)"


def sampled_method_spec(algo: str, behaviour: str, task: str, run_dir: Path) -> str | None:
    """The method spec of ``algo``'s model in ``run_dir`` deployed sampling its moves, where the
    algorithm has a policy to sample (``AlgorithmSpec.sampled_planner``) and the behaviour that
    made its data samples (:func:`offripp.collect.behaviour_samples`); else None. The one rule for
    the sampled rows of the tables and the model cards."""
    sampled_planner = ALGORITHMS[algo].sampled_planner
    if sampled_planner is None or not behaviour_samples(behaviour, task):
        return None
    return sampled_planner(run_dir)


def _sampled(config: ReproduceConfig, algo: str, behaviour: str, run_dir: Path) -> dict[str, str]:
    """The row key and spec of ``algo``'s model in ``run_dir`` deployed sampling
    (:func:`sampled_method_spec`), where ``algo`` is one of the run's; else nothing."""
    spec = sampled_method_spec(algo, behaviour, config.task, run_dir) if algo in config.algos else None
    return {} if spec is None else {f"{behaviour}/{algo}{SAMPLED_ROW_SUFFIX}": spec}


def shipped_run_dir(models: str | Path, algo: str, task: str, behaviour: str) -> Path:
    """The folder of a trained model shipped (or kept) in ``models``: ``models/<algo>/<task>-<behaviour>``,
    e.g. ``models/offripp/light-expert`` for OffRIPP trained on the light task's expert data."""
    return Path(models) / algo / f"{task}-{behaviour}"


def _reference_methods(config: ReproduceConfig) -> dict[str, str]:
    """Table row key -> method spec of the rows that are not trained here: each dataset's
    behaviour, and (Table I) greedy planning and RAOr."""
    methods: dict[str, str] = {}
    for behaviour in config.behaviours:
        specs = behaviour_specs(behaviour, config.task)
        if len(specs) > 1:
            # A medium behaviour mixes checkpoints: its row pools each of them on the instances.
            for spec in specs:
                methods[f"{behaviour}/behaviour/{weights_path(spec).stem}"] = spec
        else:
            methods[f"{behaviour}/behaviour"] = specs[0]
    if PAPER_TABLES[config.task].solver_rows:  # the paper's Table II has none
        methods["solver/greedy"] = "greedy"
        methods["solver/raor"] = config.raor
        for index, spec in enumerate(config.raor_extra, start=1):
            methods[f"solver/raor{index}"] = spec
    return methods


def reproduce_table(config: ReproduceConfig, out: str | Path, progress: bool = True,
                    in_progress: str | Path | None = None, models: str | Path | None = None) -> Path:
    """Run (or resume) the whole Table I pipeline (Table II for a fruit3d config); returns the
    path of table1.md (table2.md). ``in_progress``: a folder that receives a copy of every
    unfinished training's newest checkpoint (``DATASET-RUN``, e.g. ``greedy-offripp``), to
    commit, from which a later call resumes when ``out`` is gone (see :func:`_train_all`).

    ``models``: collect and train nothing; the learned rows are the finished models in
    ``models`` (:func:`shipped_run_dir`, e.g. the repository's ``models/`` folder), evaluated
    with the behaviours and solvers in one evaluation run (``out/eval``). A model that is
    missing or unfinished leaves its row's cells empty ("-"), with a warning."""

    config.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "reproduce_config.json")
    for behaviour in config.behaviours:
        resolve_behaviour(behaviour, 0, config.task)  # fail early if a behaviour policy is not shipped
    if models is not None:
        return _table_of_trained_models(config, out, Path(models), progress)

    methods: dict[str, str] = {}  # table row key -> method spec
    trainings = []
    for behaviour in config.behaviours:
        dataset_dir = out / "datasets" / behaviour
        collect(CollectConfig(behaviour=behaviour, episodes=config.dataset_episodes, seed=config.seed,
                              env=config.env, episodes_per_shard=config.episodes_per_shard,
                              workers=config.workers, task=config.task, fruit3d=config.fruit3d),
                dataset_dir, progress=progress)
        for algo in config.algos:
            for seed in config.seeds():
                name = config.run_name(algo, seed)
                run_dir = out / "runs" / behaviour / name
                trainings.append((algo, dataset_dir, run_dir, config.replace(seed=seed)))
                methods[f"{behaviour}/{name}"] = _method_spec(algo, run_dir)
                if seed == config.seed:  # the first training seed's model
                    methods.update(_sampled(config, algo, behaviour, run_dir))
    _train_all(trainings, config.workers, progress, None if in_progress is None else Path(in_progress))
    methods.update(_reference_methods(config))

    rows = []
    for key, spec in methods.items():
        eval_dir = out / "eval" / key.replace("/", "__")
        rows.extend((key, row) for row in _evaluate_once(config.eval_config([spec]), eval_dir, progress))
    return write_table(rows, config, out)


def _table_of_trained_models(config: ReproduceConfig, out: Path, models: Path, progress: bool) -> Path:
    """Table I/II of the finished models in ``models`` with the behaviours and solvers, from
    one evaluation run over all of them (see :func:`reproduce_table`)."""
    methods: dict[str, str] = {}
    missing: list[str] = []
    for behaviour in config.behaviours:
        for algo in config.algos:
            run_dir = shipped_run_dir(models, algo, config.task, behaviour)
            model = run_dir / "model.pt"
            try:
                payload = load_checkpoint(model) if model.exists() else None
            except CheckpointError as err:
                raise ConfigError(f"{model} is not a readable trained model ({err})") from None
            if payload is not None and training_finished(payload):
                # A model in the wrong folder would fill another dataset's row.
                trained = payload.get("dataset", {})
                if (payload.get("algo"), trained.get("behaviour"), trained.get("task")) != (algo, behaviour,
                                                                                          config.task):
                    raise ConfigError(f"{model} is {payload.get('algo')} trained on the {trained.get('task')} "
                                      f"{trained.get('behaviour')!r} data, not {algo} on the {config.task} "
                                      f"{behaviour!r} data its folder names")
                # ... and a model of another scale would sit under this preset's headings.
                if trained.get("episodes") != config.dataset_episodes:
                    raise ConfigError(f"{model} was trained on {trained.get('episodes')} episodes of data; this "
                                      f"reproduction's datasets have {config.dataset_episodes} (the shipped models "
                                      "are the paper's scale: --preset paper)")
                passes = _passes(algo, config)
                if passes is not None and float(payload.get("passes", passes)) != passes:
                    raise ConfigError(f"{model} made {payload.get('passes')} passes over its data; this "
                                      f"reproduction's {algo} row is {passes} passes")
                methods[f"{behaviour}/{algo}"] = _method_spec(algo, run_dir)
                methods.update(_sampled(config, algo, behaviour, run_dir))
            else:
                missing.append(str(run_dir))
    if missing:
        warnings.warn(f"no finished model in {', '.join(missing)}: their cells stay empty", stacklevel=3)
    methods.update(_reference_methods(config))
    specs = list(dict.fromkeys(methods.values()))  # greedy planning is also the greedy data's behaviour
    eval_dir = out / "eval"
    try:
        saved = EvalConfig.load(eval_dir / "config.json").methods if (eval_dir / "config.json").exists() else specs
    except (OSError, ConfigError, ValueError):
        saved = None
    if saved is None or _without_paths(saved) != _without_paths(specs):
        # Another set of models (one more has finished): the table stays one evaluation run.
        # (Only moved paths, as --models given another way, are left to _evaluate_once.)
        warnings.warn(f"{eval_dir} evaluated other methods; evaluating all {len(specs)} again in one run",
                      stacklevel=3)
        for name in ("results.csv", _WEIGHTS_RECORD):
            (eval_dir / name).unlink(missing_ok=True)
    by_spec: dict[str, list[Any]] = {spec: [] for spec in specs}
    for row in _evaluate_once(config.eval_config(specs), eval_dir, progress):
        by_spec[row.method].append(row)
    table = write_table([(key, row) for key, spec in methods.items() for row in by_spec[spec]], config, out)
    note = (f"\nLearned rows: the trained models in `{models}` (`<algo>/{config.task}-<dataset>`), "
            f"all rows from one evaluation run (`{eval_dir}`).")
    if missing:
        note += f" Not trained yet (empty cells): {', '.join(f'`{m}`' for m in missing)}."
    table.write_text(table.read_text() + note + "\n")
    return table


def _row_label(algo: str, config: ReproduceConfig) -> str:
    """The table row of ``algo``: the paper's name, with the share of the data a run made
    fewer (or more) than one pass over."""
    label = ALGORITHMS[algo].row(config.task)
    passes = _passes(algo, config)
    if passes is None or passes == 1:
        return label
    return f"{label}, {100 * passes:g}% of one pass" if passes < 1 else f"{label}, {passes:g} passes"


# (row attribute, scale, CSV column stem, what the table says it is, whether the paper's
# table reports this metric: then its numbers stand beside ours) of each table's cells; also
# the metrics of a shipped model's card (scripts/model_card.py)
TABLE_METRICS = {
    "light": [("cov_trace", 1.0, "cov_trace", "Final Tr(P), mean ± std over {n} instances per budget (lower is better)",
               True)],
    "fruit3d": [("detection_rate", 100.0, "detection_rate",
                 "Fruit detection rate in % of the fruit voxels, mean ± std over {n} instances per budget "
                 "(higher is better)", False),
                ("detection_rate_reference", 100.0, "detection_rate_of_n",
                 "The same episodes in % of N, the sampled fruit count (the paper's denominator)", True)],
}


def write_table(rows: list[tuple[str, Any]], config: ReproduceConfig, out: Path) -> Path:
    """table1.md and table1.csv in the paper's layout (dataset blocks, then solvers); for a
    fruit3d config table2.md / .csv (dataset blocks; detection rate over the fruit voxels,
    then the same table over N).

    A learned row with several training seeds pools the instances of all its models (mean ±
    std over them, as a single-seed cell) and adds the range of the per-seed means in
    brackets; the CSV has each seed's mean."""

    budgets = list(config.budgets)
    paper_table = PAPER_TABLES[config.task]
    scale = f"datasets of {config.dataset_episodes} episodes on {paper_table.scale(config)}"
    parts_md: list[str] = []
    records: dict[tuple[str, str, float], dict[str, Any]] = {}  # (block, label, budget) -> CSV row, all metrics
    paper_only: list[dict[str, Any]] = []  # the paper's cells of rows not evaluated (yet): in the picture only
    row_order: dict[tuple[str, str], int] = {}  # (block, label) -> its position in the table
    for metric_index, (attribute, factor, column, title, beside_paper) in enumerate(TABLE_METRICS[config.task]):
        # (block, row, budget) -> training seed (None: not a trained model) -> values per instance
        cells_by_seed: dict[tuple[str, str, float], dict[int | None, list[float]]] = {}
        for key, row in rows:
            block, name = key.split("/")[:2]
            name, seed = config.split_run_name(name)
            cells_by_seed.setdefault((block, name, row.budget), {}).setdefault(seed, []).append(
                factor * float(getattr(row, attribute)))
        paper_header = [f"Paper (budget {' / '.join(f'{b:g}' for b in budgets)})"] if beside_paper else []
        lines = ["| Model | " + " | ".join([*(f"Budget {b:g}" for b in budgets), *paper_header]) + " |",
                 "|---|" + "---|" * (len(budgets) + len(paper_header))]

        def add(block: str, name: str, label: str, in_paper: bool = True) -> None:
            """One table row (``in_paper``: the paper's table has the row ``name`` of ``block``)."""
            row_order.setdefault((block, label), len(row_order))
            papers = {budget: paper_table_cell(config.task, block, name, budget) if beside_paper and in_paper else None
                      for budget in budgets}
            cells = []
            for budget in budgets:
                by_seed = cells_by_seed.get((block, name, float(budget)))
                paper = papers[budget]
                if not by_seed:
                    cells.append("-")
                    if paper is not None:
                        paper_only.append({"dataset": block, "model": label, "budget": budget, "paper_mean": paper[0]})
                    continue
                trained = None not in by_seed
                cell = pool_seeds({seed if trained else 0: values for seed, values in by_seed.items()})
                seed_means = cell.seed_means if trained else {}
                cells.append(cell.markdown())
                record = records.setdefault((block, label, budget), {"dataset": block, "model": label, "budget": budget})
                suffix = "" if metric_index == 0 else f"_{column}"  # the first metric's names predate the others
                record.update({f"mean_{column}": cell.mean, f"std_{column}": cell.std, "instances": cell.instances,
                               "seeds": len(seed_means) or "",
                               f"seed_means{suffix}": cell.seed_means_text() if trained else "",
                               f"std_of_seed_means{suffix}": mean_std(seed_means.values())[1] if seed_means else ""})
                if beside_paper:
                    record.update({"paper_mean": paper[0] if paper else "",
                                   "paper_std": paper[1] if paper and paper[1] is not None else ""})
            if beside_paper:
                cells.append(" / ".join("-" if paper is None else
                                        f"{paper[0]:.2f}" + ("" if paper[1] is None else f" ± {paper[1]:.2f}")
                                        for paper in papers.values()))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")

        for behaviour in config.behaviours:
            lines.append(f"| **{behaviour.capitalize()} dataset** |" + " |" * (len(budgets) + len(paper_header)))
            add(behaviour, "behaviour", BEHAVIOUR_ROW_NAME)
            for algo in _learned_row_order():
                if algo in config.algos:
                    add(behaviour, algo, _row_label(algo, config))
            for algo in _learned_row_order():
                if _sampled(config, algo, behaviour, Path()):
                    add(behaviour, f"{algo}{SAMPLED_ROW_SUFFIX}", sampled_row_name(algo, config), in_paper=False)
        if paper_table.solver_rows:
            lines.append("| **Non-learning IPP solvers** |" + " |" * (len(budgets) + len(paper_header)))
            add("solver", "greedy", "Greedy Planning")
            add("solver", "raor", f"RAOr ({config.raor})")
            for index, spec in enumerate(config.raor_extra, start=1):
                add("solver", f"raor{index}", f"RAOr ({spec})", in_paper=False)
        header = title.format(n=config.eval_episodes) + (f"; {scale}." if metric_index == 0 else ".")
        if metric_index == 0:
            header += paper_table.instances_note(config)
        if len(config.seeds()) > 1 and metric_index == 0:
            header += (f" Learned rows pool {len(config.seeds())} training seeds ({', '.join(map(str, config.seeds()))}): "
                       "mean ± std over all their instances, [lowest-highest per-seed mean].")
        parts_md.append(header + "\n\n" + "\n".join(lines) + "\n")
    table = out / f"{config.table_name}.md"
    table.write_text("\n".join(parts_md))
    first, *others = [column for _, _, column, _, _ in TABLE_METRICS[config.task]]
    columns = ["dataset", "model", "budget", f"mean_{first}", f"std_{first}", "instances", "seeds", "seed_means",
               "std_of_seed_means", "paper_mean", "paper_std"]
    for column in others:
        columns += [f"mean_{column}", f"std_{column}", f"seed_means_{column}", f"std_of_seed_means_{column}"]
    csv_rows = list(records.values())
    _write_records(table.with_suffix(".csv"), csv_rows, columns)
    table.with_suffix(".json").write_text(json.dumps(csv_rows, indent=1))
    # the picture of the metric printed beside the paper's
    column = next(metric[2] for metric in TABLE_METRICS[config.task] if metric[4])
    in_order = sorted(csv_rows + paper_only, key=lambda r: row_order[r["dataset"], r["model"]])
    plot_table_vs_paper(in_order, table.with_suffix(".png"), value=f"mean_{column}",
                        ylabel=paper_table.plot_label, log_y=paper_table.plot_log_y)
    if paper_table.paired_metric is not None:
        paired = write_paired_table(rows, config, out / "paired.md", paper_table.paired_metric)
        if paired is not None:
            table.write_text(table.read_text() + f"\nPaired comparisons on the same instances: `{paired.name}`.\n")
    return table


def write_paired_table(rows: list[tuple[str, Any]], config: ReproduceConfig, path: Path,
                       metric: PairedMetric) -> Path | None:
    """The within-run paired comparisons of a table's learned rows (``path``, Markdown; the
    models deployed sampling among them): in each dataset block every learned row against the
    block's behaviour (all its policies' mean per instance), then every two learned rows of one
    training seed against each other,
    the one later in the table first. The rows of one reproduction share their instances, so
    each (budget, episode) pairs up. ``metric``: what is compared (:class:`PairedMetric`: the
    field, shown times its ``scale``, and which way is better). None (and no file) when no
    block has anything to pair."""
    better = "lower" if metric.lower_is_better else "higher"
    specs: dict[str, list[str]] = {}  # table row key without a behaviour's checkpoint -> its specs
    for key, row in rows:
        block, name = key.split("/")[:2]
        specs.setdefault(f"{block}/{name}", [])
        if row.method not in specs[f"{block}/{name}"]:
            specs[f"{block}/{name}"].append(row.method)
    budgets = list(config.budgets)
    lines = [f"Paired on the same {config.eval_episodes} instances per budget (every row of this table plays "
             f"them): difference = first - second in {metric.name} ({better} is better: "
             f"{'negative' if metric.lower_is_better else 'positive'} = first {better}) ± the "
             "standard error of the per-instance differences (- with one instance), (instances where the first is "
             f"{better} / n). A behaviour of several policies is their mean on each instance.", "",
             "| dataset | first | second | " + " | ".join(f"Budget {b:g}" for b in budgets) + " |",
             "|---|---|---|" + "---|" * len(budgets)]
    compared = 0
    for block in config.behaviours:
        learned = []  # (label, spec, seed) in the table's order
        for algo in _learned_row_order():
            for seed in config.seeds():
                key = f"{block}/{config.run_name(algo, seed)}"
                if algo in config.algos and key in specs:
                    label = _row_label(algo, config) + (f" (seed {seed})" if len(config.seeds()) > 1 else "")
                    learned.append((label, specs[key][0], seed))
        for algo in _learned_row_order():  # the models deployed sampling (the first seed's), as in the table
            key = f"{block}/{algo}{SAMPLED_ROW_SUFFIX}"
            if key in specs:
                learned.append((sampled_row_name(algo, config), specs[key][0], config.seed))
        # the block's own rows (greedy planning is also the solvers' row, evaluated again there)
        block_rows = [row for key, row in rows if key.split("/")[0] == block]
        behaviour = specs.get(f"{block}/behaviour")
        comparisons = [(label, spec, BEHAVIOUR_ROW_NAME, behaviour) for label, spec, _ in learned if behaviour]
        comparisons += [(first[0], first[1], second[0], [second[1]]) for i, first in reversed(list(enumerate(learned)))
                        for second in reversed(learned[:i]) if first[2] == second[2]]
        for first_label, first_spec, second_label, second_specs in comparisons:
            pairs = [dataclasses.replace(pair, ours=metric.scale * pair.ours, theirs=metric.scale * pair.theirs)
                     for pair in pair_in_run(block_rows, first_spec, second_specs, metric.field)]
            summaries = {s.budget: s for s in summarise_pairs(pairs, metric.lower_is_better)}
            cells = [summaries[float(b)].cell(won="") if float(b) in summaries else "-" for b in budgets]
            lines.append(f"| {block} | {first_label} | {second_label} | " + " | ".join(cells) + " |")
            compared += 1
    if not compared:
        path.unlink(missing_ok=True)  # an earlier call's comparisons are not this table's
        return None
    path.write_text("\n".join(lines) + "\n")
    return path


# ----------------------------------------------------------------------------- planning time
@contextlib.contextmanager
def _one_core() -> Iterator[None]:
    """One torch thread and one BLAS thread in this process, restored afterwards: planning
    times measured inside it are those of one core."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with blas_controller().limit(limits=1, user_api="blas"):
            yield
    finally:
        torch.set_num_threads(threads)


def reproduce_planning_time(methods: dict[str, str], out: str | Path, budget: float = 8.0, episodes: int = 10,
                            env: LightConfig | None = None, seed: int = 0, progress: bool = True) -> Path:
    """Total planning time per trajectory of each method (label -> method spec), measured the
    same way for all in one run on the same instances, one process (no worker contention).
    Writes ``planning_time.md`` / ``.csv``; paper: OffRIPP 0.64 s, BC 0.62 s, RAOr 6.11 s."""

    out = Path(out)
    config = EvalConfig(methods=list(methods.values()), budgets=[budget], episodes=episodes, seed=seed,
                        env=env or LightConfig(), workers=1, pictures=False)
    with _one_core():  # one core for every method, as the paper's per-trajectory figure
        rows = evaluate(config, out_dir=out / "eval", progress=progress)
    lines = [f"Planning time per trajectory at budget {budget:g}, {episodes} instances, one process "
             "(wall time inside the planner; the environment's GP updates excluded).", "",
             "| method | planning time (s) | GP/env update time (s) | final Tr(P) | paper (s) |", "|---|---|---|---|---|"]
    records = []
    for label, spec in methods.items():
        group = [r for r in rows if r.method == spec]
        plan, env_time, trace = (mean_std(getattr(r, key) for r in group)
                                 for key in ("planning_time_s", "env_time_s", "cov_trace"))
        paper = PUBLISHED_PLANNING_TIME_S.get(label.lower())
        lines.append(f"| {label} | {plan[0]:.3f} ± {plan[1]:.3f} | {env_time[0]:.3f} | {trace[0]:.2f} ± {trace[1]:.2f} "
                     f"| {paper if paper is not None else '-'} |")
        records.append({"method": label, "spec": spec, "planning_time_s": plan[0], "planning_time_std": plan[1],
                        "env_time_s": env_time[0], "cov_trace": trace[0]})
    (out / "planning_time.md").write_text("\n".join(lines) + "\n")
    _write_records(out / "planning_time.csv", records)
    return out / "planning_time.md"


# ----------------------------------------------------------------------------- frontier
def reproduce_frontier(methods: dict[str, str], out: str | Path, raor_iterations: Sequence[int] = (1, 2, 4, 8, 16, 32),
                       budgets: Sequence[float] = (6.0, 8.0, 10.0), episodes: int = 50,
                       env: LightConfig | None = None, seed: int = 0, progress: bool = True) -> Path:
    """The quality-vs-planning-time frontier (the paper's second claim): final Tr(P) against
    planning time per trajectory of ``methods`` (label -> method spec) and of RAOr at each of
    ``raor_iterations``, all on the same instances, one method at a time in this process on
    one core (one torch and BLAS thread), so their times compare.

    Writes ``frontier.md`` (per budget: every method's Tr(P) and time; for each non-RAOr
    method, RAOr's Tr(P) at the same planning time, interpolated in log time along its
    curve, and the fewest iterations at which RAOr is at least as good), ``frontier.csv`` and
    ``frontier.png``. Each method's evaluation is kept under ``out/eval/`` and reused by a
    later call with the same settings (resumable; weights that changed are evaluated again)."""
    out = Path(out)
    raor = {f"RAOr ({n})": f"raor:iterations={int(n)}" for n in raor_iterations}
    clash = sorted(set(methods) & set(raor))
    if clash:
        raise ConfigError(f"method label {', '.join(clash)} is one of the RAOr rows the frontier adds; "
                          "label it otherwise")
    everything = {**methods, **raor}
    rows: dict[str, list[Any]] = {}
    with _one_core():
        for label, spec in everything.items():
            config = EvalConfig(methods=[spec], budgets=list(budgets), episodes=episodes, seed=seed,
                                env=env or LightConfig(), workers=1, pictures=False)
            rows[label] = _evaluate_once(config, out / "eval" / _folder_name(label), progress)
    records = []
    for label, spec in everything.items():
        iterations = int(spec.split("=")[1]) if label in raor else None
        for budget in budgets:
            group = [r for r in rows[label] if float(r.budget) == float(budget)]
            trace, plan = mean_std(r.cov_trace for r in group), mean_std(r.planning_time_s for r in group)
            records.append({"method": label, "spec": spec, "budget": float(budget), "iterations": iterations,
                            "instances": len(group), "cov_trace": trace[0], "cov_trace_std": trace[1],
                            "planning_time_s": plan[0], "planning_time_std": plan[1]})
    _write_records(out / "frontier.csv", records)
    plot_frontier(records, out / "frontier.png")
    lines = [f"Final Tr(P) (lower is better) against planning time per trajectory, {episodes} instances per "
             "budget, one core, one method at a time (wall time inside the planner). RAOr at equal time: its "
             "Tr(P) interpolated in log time between the two settings that bracket the method's time.", ""]
    for budget in budgets:
        at_budget = [r for r in records if r["budget"] == float(budget)]
        curve = sorted((r for r in at_budget if r["iterations"] is not None), key=lambda r: r["planning_time_s"])
        lines += [f"Budget {budget:g}:", "",
                  "| method | planning time (s) | final Tr(P) | RAOr at equal time | RAOr at least as good from |",
                  "|---|---|---|---|---|"]
        for r in at_budget:
            if r["iterations"] is not None:
                lines.append(f"| {r['method']} | {r['planning_time_s']:.3f} | {r['cov_trace']:.2f} ± "
                             f"{r['cov_trace_std']:.2f} | | |")
                continue
            equal = _interpolate_log_time(curve, r["planning_time_s"])
            better = [c for c in sorted(curve, key=lambda c: c["iterations"]) if c["cov_trace"] <= r["cov_trace"]]
            if better:
                first = better[0]
                plural = "" if first["iterations"] == 1 else "s"
                overtakes = f"{first['iterations']} iteration{plural} ({first['planning_time_s']:.3f} s)"
            else:
                overtakes = "never, up to the largest setting"
            lines.append(f"| {r['method']} | {r['planning_time_s']:.3f} | {r['cov_trace']:.2f} ± {r['cov_trace_std']:.2f} "
                         f"| {equal} | {overtakes} |")
        lines.append("")
    (out / "frontier.md").write_text("\n".join(lines))
    return out / "frontier.md"


def _folder_name(label: str) -> str:
    """A file-system-safe folder name for a method label."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in label).strip("_") or "method"


def _interpolate_log_time(curve: list[dict[str, Any]], seconds: float) -> str:
    """RAOr's Tr(P) at ``seconds`` along ``curve`` (records sorted by planning time),
    linear in log time between the bracketing settings; a note when outside the curve."""
    if not curve:
        return "-"
    if seconds < curve[0]["planning_time_s"]:
        return f"faster than RAOr's fastest setting ({curve[0]['planning_time_s']:.3f} s)"
    if seconds > curve[-1]["planning_time_s"]:
        return f"slower than RAOr's slowest setting ({curve[-1]['planning_time_s']:.3f} s)"
    for low, high in zip(curve, curve[1:]):
        if low["planning_time_s"] <= seconds <= high["planning_time_s"]:
            span = math.log(high["planning_time_s"]) - math.log(low["planning_time_s"])
            w = 0.0 if span == 0 else (math.log(seconds) - math.log(low["planning_time_s"])) / span
            return f"{(1 - w) * low['cov_trace'] + w * high['cov_trace']:.2f}"
    return f"{curve[-1]['cov_trace']:.2f}"


# ----------------------------------------------------------------------------- dataset size
def reproduce_datasize(dataset_dir: str | Path, sizes: list[int], out: str | Path, budget: float = 10.0,
                       episodes: int = 50, config: ReproduceConfig | None = None, progress: bool = True,
                       seeds: list[int] | None = None) -> Path:
    """OffRIPP trained on the first N episodes of a dataset for each N, evaluated at one budget,
    with RAOr as a horizontal line (the paper's dataset-size figure). Resumable per model.

    ``seeds`` (default: the config's seed) trains one model per training seed and size
    (network initialisation and sampling; the N episodes are the same), all evaluated on the
    same instances. With one seed a point's error bar is the std over instances; with several,
    the std of the per-seed means, i.e. the run-to-run spread. ``DIR/datasize.csv`` has the
    points, ``DIR/datasize_runs.csv`` every model's own mean and std."""

    config = config or ReproduceConfig()
    seeds = sorted(set(seeds)) if seeds else [config.seed]
    out = Path(out)
    dataset = OfflineDataset(dataset_dir)
    _require_light(dataset, "the dataset-size study")
    env = config.eval_env(dataset.config.env)
    models = []  # (size, seed, method spec)
    for size in sorted(set(sizes)):
        if size > dataset.num_episodes:
            raise ConfigError(f"dataset {dataset_dir} has {dataset.num_episodes} episodes, fewer than {size}")
        transitions = sum(len(e.action) for e in _first(dataset.iter_episodes(), size))
        for seed in seeds:
            run = out / config.run_name(f"offripp_n{size}", seed)
            training = config.replace(seed=seed).algo_config("offripp")
            if not _trained(run / "model.pt", training):
                subset = lambda epoch, n=size, s=seed: _first(dataset_sequences(dataset, epoch, s, shuffle=False), n)  # noqa: E731
                train_offripp(training, subset, run, transitions, progress, {"path": str(dataset_dir), "episodes": size})
            models.append((size, seed, f"offripp:{run}"))

    def final_traces(name: str, spec: str) -> list[float]:
        # One evaluation per method, all on the same seeded instances: adding sizes or seeds
        # later reuses the evaluations already done.
        eval_dir = out / "eval" / name
        eval_config = EvalConfig(methods=[spec], budgets=[budget], episodes=episodes, seed=config.seed, env=env,
                                 workers=config.workers, pictures=False)
        return [r.cov_trace for r in _evaluate_once(eval_config, eval_dir, progress)]

    per_model = [(size, seed, *mean_std(final_traces(Path(spec.split(":", 1)[1]).name, spec)))
                 for size, seed, spec in models]
    curve = []
    for size in sorted(set(sizes)):
        runs = [run for run in per_model if run[0] == size]
        spread = mean_std([run[2] for run in runs])
        curve.append((size, spread[0], runs[0][3] if len(runs) == 1 else spread[1], len(runs)))
    raor = mean_std(final_traces("raor", config.raor))

    png = plot_datasize([point[:3] for point in curve], raor, out / "datasize.png", budget=budget,
                        error="std over instances" if len(seeds) == 1 else f"std over {len(seeds)} training seeds")
    with (out / "datasize.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["episodes", "mean_cov_trace", "std_cov_trace", "seeds"])
        writer.writerows(curve)
        writer.writerow(["raor", *raor, ""])
    _write_records(out / "datasize_runs.csv",
                   [{"episodes": size, "seed": seed, "mean_cov_trace": mean, "std_cov_trace": std}
                    for size, seed, mean, std in per_model])
    return png


def _require_light(dataset: Any, what: str) -> None:
    """The paper's dataset-size figure and our tau sweep are light-task studies (final Tr(P),
    RAOr as the line): a fruit3d dataset gets a clear error instead of a light evaluation."""
    if dataset.task != "light":
        raise ConfigError(f"{dataset.directory} is a {dataset.task} dataset; {what} is implemented for light "
                          "datasets (train and evaluate fruit3d runs with offripp train / evaluate --task fruit3d)")


def _first(iterable, count: int):
    for i, item in enumerate(iterable):
        if i >= count:
            return
        yield item


# ----------------------------------------------------------------------------- tau sweep
def sweep_tau(dataset_dir: str | Path, taus: list[float], rules: list[str], out: str | Path,
              budgets: list[float] | None = None, episodes: int = 10, config: ReproduceConfig | None = None,
              progress: bool = True, seeds: list[int] | None = None) -> Path:
    """Train OffRIPP for every (threshold rule, tau) and training seed on one dataset, evaluate
    each model on the same seeded instances, and write ``sweep.md`` / ``sweep.csv``.

    ``seeds`` (default: the config's seed) trains one model per seed; a cell then pools their
    instances as Table I does (mean ± std, [lowest-highest per-seed mean]). Trainings run
    side by side with ``config.workers``; resumable per model and per evaluation, so adding
    τ values or seeds later reuses what is done."""

    config = config or ReproduceConfig()
    budgets = list(budgets or config.budgets)
    seeds = sorted(set(seeds)) if seeds else [config.seed]
    out = Path(out)
    dataset_dir = Path(dataset_dir)
    dataset = OfflineDataset(dataset_dir)
    _require_light(dataset, "the tau sweep")
    runs: dict[tuple[str, float], dict[int, Path]] = {}
    trainings = []
    for rule in rules:
        for tau in taus:
            variant = config.replace(offripp=config.offripp.replace(threshold=tau, threshold_rule=rule))
            for seed in seeds:
                run = out / config.run_name(f"{rule}_tau{tau:g}", seed)
                trainings.append(("offripp", dataset_dir, run, variant.replace(seed=seed)))
                runs.setdefault((rule, tau), {})[seed] = run
    _train_all(trainings, config.workers, progress)

    def evaluated(run: Path) -> list[Any]:
        eval_config = EvalConfig(methods=[f"offripp:{run}"], budgets=budgets, episodes=episodes, seed=config.seed,
                                 env=config.eval_env(dataset.config.env), workers=config.workers, pictures=False)
        return _evaluate_once(eval_config, out / "eval" / run.name, progress)

    rows = {run: evaluated(run) for by_seed in runs.values() for run in by_seed.values()}

    seed_note = f", {len(seeds)} training seeds pooled: mean ± std, [lowest-highest per-seed mean]" if len(seeds) > 1 else ""
    lines = [f"OffRIPP tau sweep on {dataset_dir} ({episodes} instances per budget{seed_note}; final Tr(P), lower "
             "is better). tau -> 0 admits every supported slot (greedy Q), tau -> 1 only the behaviour's favourite "
             "(imitation).", "",
             "| rule | tau | " + " | ".join(f"B={b:g}" for b in budgets) + " |", "|---|---|" + "---|" * len(budgets)]
    records = []
    for (rule, tau), by_seed in runs.items():
        cells = []
        for budget in budgets:
            cell = pool_seeds({seed: [r.cov_trace for r in rows[run] if r.budget == budget]
                               for seed, run in by_seed.items()})
            cells.append(cell.markdown())
            records.append({"rule": rule, "tau": tau, "budget": budget, "mean_cov_trace": cell.mean,
                            "std_cov_trace": cell.std, "instances": cell.instances, "seeds": len(by_seed),
                            "seed_means": cell.seed_means_text()})
        lines.append(f"| {rule} | {tau:g} | " + " | ".join(cells) + " |")
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    _write_records(out / "sweep.csv", records)
    return out / "sweep.md"
