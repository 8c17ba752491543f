"""Typed configurations with named presets, saved next to every artifact they produce.

``quick`` is the embedded default (minutes on 2 CPU cores); ``paper`` is the paper's scale.
Every config is a dataclass that round-trips through JSON (``save``/``load``); unknown keys
and wrong types are rejected with a clear error instead of being silently ignored.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from offripp.io import atomic_write_bytes

T = TypeVar("T", bound="ConfigBase")

# The light field's draw orders (offripp/envs/light/field.py draws them; defined here, the
# lowest layer, so that configs and envs share one definition): "interleaved" is the
# reference's, "blocked" offripp's earlier one. A config that names none was written with it.
FIELD_ORDERS = ("interleaved", "blocked")
REFERENCE_FIELD_ORDER = "interleaved"
LEGACY_FIELD_ORDER = "blocked"


class ConfigError(ValueError):
    """A configuration file or value is invalid."""


@dataclass
class ConfigBase:
    """JSON round-trip and validation shared by every config."""

    # The value a key takes when a saved file lacks it because it was written before the
    # field existed, where that differs from a new config's default (e.g. the field order:
    # new configs draw the reference's, old files were made with the legacy one).
    LEGACY_VALUES: ClassVar[dict[str, Any]] = {}
    # Keys renamed since files were saved, old name -> new name: a saved file may use the
    # old one (not both), so existing runs and shipped models keep loading.
    RENAMED_KEYS: ClassVar[dict[str, str]] = {}
    # Class names this config was saved under before a rename (the "kind" of old files).
    FORMER_NAMES: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> Path:
        text = json.dumps({"kind": type(self).__name__, **self.to_dict()}, indent=2) + "\n"
        return atomic_write_bytes(path, text.encode())

    @classmethod
    def from_dict(cls: type[T], data: dict[str, Any]) -> T:
        if not isinstance(data, dict):
            raise ConfigError(f"{cls.__name__}: expected a JSON object")
        data = {**cls.LEGACY_VALUES, **cls.current_keys(data)}
        kind = data.pop("kind", cls.__name__)
        if kind != cls.__name__ and kind not in cls.FORMER_NAMES:
            raise ConfigError(f"expected a {cls.__name__} config, the file holds a {kind}")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"{cls.__name__}: unknown key(s) {', '.join(sorted(unknown))}; "
                              f"valid keys: {', '.join(sorted(names))}")
        values = {key: _coerce(cls.__name__, key, hints[key], value) for key, value in data.items()}
        config = cls(**values)
        config.validate()
        return config

    @classmethod
    def current_keys(cls, data: dict[str, Any]) -> dict[str, Any]:
        """``data`` (a saved config's dict) with renamed keys under their current names."""
        out = dict(data)
        for old, new in cls.RENAMED_KEYS.items():
            if old in out:
                if new in out:
                    raise ConfigError(f"{cls.__name__}: give {new!r} or its former name {old!r}, not both")
                out[new] = out.pop(old)
        return out

    @classmethod
    def load(cls: type[T], path: str | Path) -> T:
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {path}") from None
        except json.JSONDecodeError as err:
            raise ConfigError(f"{path}: not valid JSON ({err})") from None
        try:
            return cls.from_dict(data)
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None

    def replace(self: T, **changes: Any) -> T:
        config = dataclasses.replace(self, **changes)
        config.validate()
        return config

    def validate(self) -> None:
        """Raise ConfigError on an inconsistent value (subclasses extend)."""


def _coerce(owner: str, key: str, hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if isinstance(hint, type) and issubclass(hint, ConfigBase):
        # Nested configs (e.g. EvalConfig.env) load from their own JSON object.
        return value if isinstance(value, hint) else hint.from_dict(value)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{owner}.{key}: expected a list, got {value!r}")
        item = args[0] if args else Any
        items = [_coerce(owner, key, item, v) for v in value]
        return tuple(items) if origin is tuple else items
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{owner}.{key}: expected a number, got {value!r}")
    if hint in (int, str, bool) and not (type(value) is hint):
        raise ConfigError(f"{owner}.{key}: expected {hint.__name__}, got {value!r}")
    return value


@dataclass
class LightConfig(ConfigBase):
    """The light-intensity task (defaults: the paper's data-collection setting). Called
    ``EnvConfig`` before the fruit3d task existed: files saved under that name still load,
    and ``offripp.config.EnvConfig`` still names this class.

    ``field_order`` is the draw order of each instance's light field from its seed (the
    version of the instances, :mod:`offripp.envs.light.field`): "interleaved", the reference's
    (the default of a new config), or "blocked", offripp's earlier order. A saved
    config without the key (every dataset manifest, collection, evaluation and training config
    written before the version existed) loads as "blocked", so it goes on drawing the same
    instances it always did.
    """

    num_nodes: int = 400
    k: int = 20
    budget_range: tuple[float, ...] = (6.0, 8.0)
    sample_length: float = 0.2
    max_steps: int = 256
    length_scale: float = 0.45
    alpha: float = 1e-10
    threshold: float = 0.4
    beta: float = 1.0
    measurement_noise_std: float = 0.0
    field_order: str = REFERENCE_FIELD_ORDER

    LEGACY_VALUES: ClassVar[dict[str, Any]] = {"field_order": LEGACY_FIELD_ORDER}
    FORMER_NAMES: ClassVar[tuple[str, ...]] = ("EnvConfig",)

    def validate(self) -> None:
        if self.field_order not in FIELD_ORDERS:
            raise ConfigError(f"LightConfig.field_order must be one of {', '.join(FIELD_ORDERS)} "
                              f"(interleaved: the reference's instances; blocked: offripp's earlier order), "
                              f"got {self.field_order!r}")
        if self.num_nodes < 1:
            raise ConfigError(f"LightConfig.num_nodes must be >= 1, got {self.num_nodes}")
        if not 2 <= self.k <= self.num_nodes + 2:
            raise ConfigError(f"LightConfig.k must be in [2, num_nodes + 2], got {self.k}")
        if len(self.budget_range) != 2 or not 0 < self.budget_range[0] <= self.budget_range[1]:
            raise ConfigError(f"LightConfig.budget_range must be (low, high) with 0 < low <= high, got {self.budget_range}")
        if self.sample_length <= 0 or self.max_steps < 1:
            raise ConfigError("LightConfig.sample_length must be > 0 and max_steps >= 1")

    def check_budgets(self, budgets: list[float], owner: str) -> None:
        """Raise ConfigError for evaluation budgets this env cannot play (every positive one can)."""

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :class:`~offripp.envs.light.LightIntensityEnv`."""
        return {
            "num_nodes": self.num_nodes, "k": self.k, "budget_range": tuple(self.budget_range),
            "sample_length": self.sample_length, "max_steps": self.max_steps,
            "length_scale": self.length_scale, "alpha": self.alpha, "threshold": self.threshold,
            "beta": self.beta, "measurement_noise_std": self.measurement_noise_std,
            "field_order": self.field_order,
        }


# The fruit3d step-cost rules (offripp/envs/fruit3d/graph.py charges them; defined here, the
# lowest layer, so that the config's validation and the env share one definition).
FRUIT3D_STEP_COSTS = ("yaw_change", "graph", "always")


# The class's former name, kept for code written against it.
EnvConfig = LightConfig


@dataclass
class Fruit3DConfig(ConfigBase):
    """The 3D fruit-identification task (defaults: the reference's training setting; see
    :class:`~offripp.envs.fruit3d.Fruit3DEnv` for every field)."""

    layout: str = "random"
    budget_range: tuple[float, ...] = (7.0, 9.0)
    lattice_size: int = 50  # 50^3 x 4 = the reference's 500,000-point high-information lattice
    lattice_dtype: str = "float32"
    sample_length: float = 0.2
    max_steps: int = 256
    yaw_cost: float = 0.05
    step_cost: str = "yaw_change"  # or the reference's "graph" / "always" rule (Fruit3DEnv, decision 1)
    turn_measures: bool = True  # a yaw-only turn takes a picture (Fruit3DEnv, decision 2)
    length_scale: float = 0.5
    alpha: float = 1e-10
    threshold: float = 0.4
    beta: float = 1.0
    exploration_weight: float = 1.0
    exploitation_weight: float = 0.01
    terminal_trace_weight: float = 1.0
    terminal_missed_weight: float = 1.0

    def validate(self) -> None:
        if self.layout not in ("random", "grid"):
            raise ConfigError(f"Fruit3DConfig.layout must be 'random' or 'grid', got {self.layout!r}")
        if len(self.budget_range) != 2 or not self.yaw_cost <= self.budget_range[0] <= self.budget_range[1]:
            raise ConfigError("Fruit3DConfig.budget_range must be (low, high) with yaw_cost <= low <= high, "
                              f"got {self.budget_range}")
        if self.lattice_size < 2:
            raise ConfigError(f"Fruit3DConfig.lattice_size must be >= 2, got {self.lattice_size}")
        if self.lattice_dtype not in ("float32", "float64"):
            raise ConfigError(f"Fruit3DConfig.lattice_dtype must be 'float32' or 'float64', got {self.lattice_dtype!r}")
        if self.sample_length <= 0 or self.max_steps < 1 or self.yaw_cost < 0:
            raise ConfigError("Fruit3DConfig.sample_length must be > 0, max_steps >= 1 and yaw_cost >= 0")
        if self.length_scale <= 0 or self.alpha <= 0:
            raise ConfigError("Fruit3DConfig.length_scale and alpha must be > 0")
        if self.step_cost not in FRUIT3D_STEP_COSTS:
            raise ConfigError(f"Fruit3DConfig.step_cost must be one of {', '.join(FRUIT3D_STEP_COSTS)}, "
                              f"got {self.step_cost!r}")

    def check_budgets(self, budgets: list[float], owner: str) -> None:
        """Raise ConfigError for evaluation budgets this env cannot play: the env refuses a
        budget that cannot pay for a single turn on the spot."""
        if min(budgets) < self.yaw_cost:
            raise ConfigError(f"{owner} must be >= fruit3d.yaw_cost = {self.yaw_cost:g} for task fruit3d, "
                              f"got {budgets}")

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :class:`~offripp.envs.fruit3d.Fruit3DEnv`."""
        kwargs = self.to_dict()
        kwargs["budget_range"] = tuple(self.budget_range)
        return kwargs


@dataclass(frozen=True)
class TaskSpec:
    """A task as the configs see it: the config class of its env and the field that holds
    that config in the configs covering both tasks (``EvalConfig``, ``CollectConfig``,
    ``ReproduceConfig``: ``env`` for light, a name that predates the second task, and
    ``fruit3d``). Each layer keeps its own per-task table under the same names: the env
    class (:data:`offripp.envs.ENVS`), the network (:data:`offripp.nets.TASK_NETWORKS`),
    the dataset codec (:data:`offripp.data.codecs.CODECS`)."""

    name: str
    config_class: type[ConfigBase]
    section: str
    title: str


# The tasks: "light" (2-D light intensity) and "fruit3d" (3-D fruit identification).
# LEGACY_TASK is the task of every file written before configs and manifests named one.
LEGACY_TASK = "light"
TASKS: dict[str, TaskSpec] = {
    "light": TaskSpec("light", LightConfig, "env", "2-D light intensity"),
    "fruit3d": TaskSpec("fruit3d", Fruit3DConfig, "fruit3d", "3-D fruit identification"),
}


def task_config(config: Any, task: str | None = None) -> LightConfig | Fruit3DConfig:
    """The env config of ``task`` (default: ``config.task``) inside a config that covers
    both tasks (``config.env`` for light, ``config.fruit3d`` for fruit3d)."""
    task = task or config.task
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    return getattr(config, TASKS[task].section)


def task_of_env_config(env_config: ConfigBase) -> str:
    """The task whose env ``env_config`` configures (by its class)."""
    for spec in TASKS.values():
        if isinstance(env_config, spec.config_class):
            return spec.name
    raise ConfigError(f"{type(env_config).__name__} configures no task; expected one of "
                      + ", ".join(spec.config_class.__name__ for spec in TASKS.values()))


@dataclass
class EvalConfig(ConfigBase):
    """An evaluation run: methods x budgets x seeded instances.

    ``task`` picks the environment: "light" (start (0,0), destination (1,1), configured by
    ``env``) or "fruit3d" (start (0,0,0), no destination, configured by ``fruit3d``); the
    other task's section is kept but unused. Files written before ``task`` existed load as
    "light" runs.
    """

    methods: list[str] = field(default_factory=lambda: ["greedy", "raor"])
    budgets: list[float] = field(default_factory=lambda: [6.0, 8.0, 10.0])
    episodes: int = 50
    seed: int = 0
    env: LightConfig = field(default_factory=LightConfig)
    workers: int = 0  # 0 = one per CPU core
    pictures: bool = True
    gif: bool = False
    task: str = "light"
    fruit3d: Fruit3DConfig = field(default_factory=Fruit3DConfig)

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"EvalConfig.task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if not self.methods:
            raise ConfigError("EvalConfig.methods must name at least one method")
        if not self.budgets or not all(b > 0 and b < float("inf") for b in self.budgets):
            raise ConfigError(f"EvalConfig.budgets must be positive numbers, got {self.budgets}")
        task_config(self).check_budgets(self.budgets, "EvalConfig.budgets")
        if self.episodes < 1:
            raise ConfigError(f"EvalConfig.episodes must be >= 1, got {self.episodes}")
        if self.workers < 0:
            raise ConfigError("EvalConfig.workers must be >= 0 (0 = one per core)")
        self.env.validate()
        self.fruit3d.validate()


EVAL_PRESETS: dict[str, EvalConfig] = {
    # Embedded default: a few instances per budget, minutes on 2 cores.
    "quick": EvalConfig(episodes=4),
    # The paper's protocol: 50 seeded instances at budgets 6, 8 and 10 (Table I for light,
    # Table "3D results" for fruit3d).
    "paper": EvalConfig(episodes=50),
}

# Default methods of a preset per task: RAOr is light-only (see offripp.planners).
PRESET_METHODS = {"light": ["greedy", "raor"], "fruit3d": ["greedy", "random"]}


def eval_preset(name: str, task: str = "light") -> EvalConfig:
    """A fresh copy of a named evaluation preset for ``task``: the same episodes, budgets
    and seed for both tasks, with the task's default methods."""
    if name not in EVAL_PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose from {', '.join(EVAL_PRESETS)}")
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    config = EvalConfig.from_dict(EVAL_PRESETS[name].to_dict())
    if task == config.task:
        return config
    return config.replace(task=task, methods=list(PRESET_METHODS[task]))


# ----------------------------------------------------------------------------- collection
@dataclass
class CollectConfig(ConfigBase):
    """What to collect. ``workers`` does not change the data, everything else does.

    ``task`` "light" plays ``LightIntensityEnv`` configured by ``env``; "fruit3d" plays
    ``Fruit3DEnv`` configured by ``fruit3d``. The other task's section is unused (and left
    out of :meth:`identity`). Files written before ``task`` existed load as light configs.

    ``labeller`` (light only; a planner spec, e.g. ``raor``) labels every state the episodes
    visit: it plans on the same belief at each decision and its chosen slot and per-slot
    scores are stored (``solver_action``, ``solver_scores``) beside the executed ``action``.
    The executed move is the behaviour's, or, with probability ``labeller_drives`` per
    decision, the labeller's own (a DAgger round's mixture; 0 = the behaviour always drives).
    Empty (the default) labels nothing, and leaves the identity as it was before labels existed.
    """

    behaviour: str = "greedy"
    episodes: int = 18500
    seed: int = 0
    env: LightConfig = field(default_factory=LightConfig)
    episodes_per_shard: int = 100
    workers: int = 0  # 0 = one per core
    task: str = "light"
    fruit3d: Fruit3DConfig = field(default_factory=Fruit3DConfig)
    labeller: str = ""
    labeller_drives: float = 0.0

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"CollectConfig.task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.labeller and self.task != "light":
            raise ConfigError("CollectConfig.labeller is a light feature (its solver plans on the light GP)")
        if not 0.0 <= self.labeller_drives <= 1.0:
            raise ConfigError(f"CollectConfig.labeller_drives must lie in [0, 1], got {self.labeller_drives}")
        if self.labeller_drives and not self.labeller:
            raise ConfigError("CollectConfig.labeller_drives needs a labeller")
        if self.episodes < 1 or self.episodes_per_shard < 1:
            raise ConfigError("CollectConfig.episodes and episodes_per_shard must be >= 1")
        if self.workers < 0:
            raise ConfigError("CollectConfig.workers must be >= 0")
        self.env.validate()
        self.fruit3d.validate()

    def identity(self) -> dict[str, Any]:
        """The fields that determine the data (compared on resume, stored in the manifest).
        A light identity is exactly what it was before fruit3d existed (no ``task``, no
        ``fruit3d``), so light datasets resume and compare as before; a fruit3d one has
        ``task`` and ``fruit3d`` and no ``env``."""
        data = self.to_dict()
        data.pop("workers")
        for name, spec in TASKS.items():  # only the collected task's section
            if name != self.task:
                data.pop(spec.section)
        if self.task == LEGACY_TASK:
            data.pop("task")
        if not self.labeller:  # unlabelled datasets keep the identity they had before labels existed
            data.pop("labeller")
            data.pop("labeller_drives")
        return data

    @property
    def num_shards(self) -> int:
        return -(-self.episodes // self.episodes_per_shard)


# The collection presets of each task.
COLLECT_PRESETS: dict[str, dict[str, CollectConfig]] = {
    "light": {
        # Embedded default: a few hundred episodes, minutes on 2 cores.
        "quick": CollectConfig(episodes=300, episodes_per_shard=50),
        # The paper's datasets: 18,500 episodes, 400 nodes, k = 20, budgets 6-8.
        "paper": CollectConfig(episodes=18500),
    },
    "fruit3d": {
        # 100 episodes on a 15^3 x 4 lattice at the training budgets 7-9: seconds per shard on
        # one core (~2 ms per step, against ~20-30 ms at lattice 50).
        "quick": CollectConfig(task="fruit3d", episodes=100, episodes_per_shard=25,
                               fruit3d=Fruit3DConfig(lattice_size=15)),
        # The paper's fruit3d datasets: 18,500 trajectories each (Sec. IV-A), the reference's
        # lattice 50 and training budgets 7-9 (the Fruit3DConfig defaults).
        "paper": CollectConfig(task="fruit3d", episodes=18500),
    },
}


def collect_preset(name: str, task: str = "light") -> CollectConfig:
    """A fresh copy of the named collection preset ("quick" or "paper") of ``task``."""
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    presets = COLLECT_PRESETS[task]
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r}; choose from {', '.join(presets)}")
    return CollectConfig.from_dict(presets[name].to_dict())
