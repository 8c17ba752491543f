"""Planners: everything that picks the next neighbour slot, behind one interface.

Method specs (used by ``offripp evaluate --methods`` and later ``collect --behaviour``):

* ``greedy`` - greedy entropy planning;
* ``random`` - a uniformly random feasible slot (a floor; seeded per episode);
* ``raor`` or ``raor:iterations=200,horizon=...`` - randomised anytime orienteering with
  keyword overrides;
* ``catnipp:PATH`` or ``catnipp:path=PATH,mode=sample`` - a trained CAtNIPP checkpoint;
* ``offripp:RUN`` (or ``offripp:path=RUN,threshold=0.2``; ``tau=`` is its former name) and
  ``bc:RUN`` - offline-trained runs;
* ``guided:PATH`` or ``guided:path=PATH,moves=3,iterations=0`` - RAOr scoring the first moves a
  light CAtNIPP network ranks highest (:mod:`offripp.planners.guided`);
* ``waypoint:RUN`` or ``waypoint:MODEL.onnx`` - a BC run trained with waypoint targets,
  driving to the node it points at (:mod:`offripp.planners.waypoint`; the ``.onnx`` export
  on onnxruntime);
* ``package.module:ClassName`` - any importable class implementing :class:`Planner`.

Register more with :func:`register_planner`. Each registered planner names the evaluation
tasks it supports (``light``, ``fruit3d``; default light only): greedy and random read
only the observation conventions both envs share (action mask, neighbour rows, std in the
last feature column); ``catnipp`` loads a light or a fruit3d network (and refuses one of
the other task); so do ``offripp`` and ``bc`` (a run trained on a light or a fruit3d
dataset); RAOr is built for the light env.
``make_planner(spec, task=...)`` refuses a registered planner on a task it does not
support; a ``module:Class`` spec is the user's responsibility and allowed on every task.
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path
from typing import Any, Callable, Sequence

from offripp.config import TASKS
from offripp.io import checkpoint_file, sha256_file
from offripp.planners.base import Planner
from offripp.shipped import resolve_model_path
from offripp.planners.greedy import GreedyPlanner
from offripp.planners.random import RandomPlanner
from offripp.planners.raor import RAOrPlanner
from offripp.planners.waypoint import OnnxWaypointNetwork, WaypointNetwork, WaypointPlanner

PlannerFactory = Callable[..., Planner]
_REGISTRY: dict[str, PlannerFactory] = {}
_TASKS: dict[str, tuple[str, ...]] = {}


class UnknownMethodError(ValueError):
    """A method spec names no registered planner and no importable class."""


class UnsupportedTaskError(UnknownMethodError):
    """A registered planner does not support the requested evaluation task."""


def register_planner(name: str, factory: PlannerFactory, tasks: Sequence[str] = ("light",)) -> None:
    """Make ``name`` (or ``name:args``) usable as a method spec on the given tasks."""
    unknown = set(tasks) - set(TASKS)
    if not tasks or unknown:
        raise ValueError(f"register_planner({name!r}): tasks must be a non-empty subset of {tuple(TASKS)}, got {tasks}")
    _REGISTRY[name] = factory
    _TASKS[name] = tuple(tasks)


def available_planners(task: str | None = None) -> list[str]:
    """Registered planner names (those supporting ``task`` when given)."""
    return sorted(name for name in _REGISTRY if task is None or task in _TASKS[name])


def parse_method_options(text: str) -> dict[str, Any]:
    """The ``key=value,...`` options of a method spec as a dict (numbers and true/false
    converted); ValueError on a part without ``=``."""
    kwargs: dict[str, Any] = {}
    for part in filter(None, text.split(",")):
        if "=" not in part:
            raise ValueError(f"expected key=value in method options, got {part!r}")
        key, raw = part.split("=", 1)
        value: Any = raw
        for cast in (int, float):
            try:
                value = cast(raw)
                break
            except ValueError:
                continue
        if raw in ("true", "false"):
            value = raw == "true"
        kwargs[key.strip()] = value
    return kwargs


def split_method(spec: str) -> tuple[str, dict[str, Any]]:
    """(name, options) of a method spec: ``catnipp:PATH`` gives {"path": PATH},
    ``raor:iterations=200`` {"iterations": 200}, ``greedy`` {}."""
    name, _, arg = spec.partition(":")
    return name, parse_method_options(arg) if "=" in arg or not arg else {"path": arg}


def make_planner(spec: str, seed: int | None = None, task: str = "light") -> Planner:
    """Build a planner from a method spec for ``task``; ``seed`` goes to factories that
    accept one. Raises UnsupportedTaskError for a registered planner that does not support
    ``task`` (before building it: a checkpoint is not even opened)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    name, _, arg = spec.partition(":")
    if name in _REGISTRY:
        if task not in _TASKS[name]:
            raise UnsupportedTaskError(
                f"method {spec!r} does not support task {task!r} (it supports: {', '.join(_TASKS[name])}); "
                f"methods for {task}: {', '.join(available_planners(task))}, or module:Class for your own planner")
        factory = _REGISTRY[name]
        kwargs = split_method(spec)[1]
        if name in _WEIGHTS_METHODS and "path" in kwargs:  # a shipped policy from any folder
            kwargs["path"] = str(resolve_model_path(str(kwargs["path"])))
    elif arg and "." in name or (arg and arg[:1].isupper()):
        try:
            module = importlib.import_module(name)
            factory = getattr(module, arg)
        except (ImportError, AttributeError) as err:
            raise UnknownMethodError(f"cannot import planner class {spec!r}: {err}") from None
        kwargs = {}
    else:
        raise UnknownMethodError(
            f"unknown method {spec!r}; known: {', '.join(available_planners())}, "
            "or module:Class for your own planner")
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        params = {}
    if seed is not None and "seed" in params:
        kwargs["seed"] = seed
    if "task" in params:  # planners that serve several tasks check their weights against it
        kwargs["task"] = task
    try:
        planner = factory(**kwargs)
    except TypeError as err:
        raise UnknownMethodError(f"bad options for method {spec!r}: {err}") from None
    # Not isinstance(planner, Planner): the runtime protocol check also demands ``name``,
    # which is optional here (it defaults to the spec below).
    if not all(callable(getattr(planner, method, None)) for method in ("reset", "act")):
        raise UnknownMethodError(f"{spec!r} does not implement Planner (reset(obs, env), act(obs))")
    if not getattr(planner, "name", None):
        planner.name = spec
    return planner


# Registered methods whose ``path`` option names trained weights (a file or a run folder).
_WEIGHTS_METHODS = ("catnipp", "bc", "offripp", "guided", "waypoint")


def weights_path(spec: str) -> Path | None:
    """The weights file or run folder a learned method spec plays (``catnipp:PATH``,
    ``bc:path=RUN,...``); None for a method without one (greedy, RAOr, a user class)."""
    name, _, arg = spec.partition(":")
    if name not in _WEIGHTS_METHODS or not arg:
        return None
    path = split_method(spec)[1].get("path")
    return resolve_model_path(str(path)) if path else None


def weights_digests(spec: str) -> dict[str, str]:
    """SHA-256 of every weights file a method spec plays, by file name (a run folder: its
    ``*.pt`` files); empty for a method without weights. Lets a saved result tell whether
    the weights behind a path are still the ones it was made with."""
    path = weights_path(spec)
    if path is None:
        return {}
    files = sorted(path.glob("*.pt")) if path.is_dir() else [path]
    return {file.name: sha256_file(file) for file in files if file.is_file()}


def validate_method(spec: str, task: str = "light") -> None:
    """Raise UnknownMethodError early (before workers start) for a spec unusable on ``task``."""
    make_planner(spec, task=task)


# Greedy and random only read what both envs' observations share (mask, neighbour rows,
# std in the last feature column).
register_planner("greedy", GreedyPlanner, tasks=TASKS)
register_planner("raor", RAOrPlanner)
register_planner("random", RandomPlanner, tasks=TASKS)


def _catnipp(path: str, mode: str = "greedy", seed: int = 0, threads: int | None = None, task: str | None = None,
             **options: Any) -> Planner:
    # Imported lazily: torch is only needed when a learned planner is used.
    from offripp.planners.catnipp import CatnippPlanner

    return CatnippPlanner(path, mode=mode, seed=seed, threads=threads, task=task, **options)


register_planner("catnipp", _catnipp, tasks=TASKS)


def _offripp(path: str, threshold: float | None = None, threshold_rule: str | None = None,
             task: str | None = None, tau: float | None = None) -> Planner:
    # Imported lazily, as catnipp: torch is only needed when a learned planner is used.
    from offripp.planners.offripp import OffRIPPPlanner

    return OffRIPPPlanner(path, threshold=threshold, threshold_rule=threshold_rule, task=task, tau=tau)


def _bc(path: str, mode: str = "greedy", seed: int = 0, task: str | None = None) -> Planner:
    planner = _catnipp(str(checkpoint_file(path)), mode=mode, seed=seed, task=task)
    planner.name = f"bc:{path}"
    return planner


def _guided(path: str, moves: int = 3, iterations: int = 0, seed: int = 0, task: str | None = None,
            episode_seed: int | None = None) -> Planner:
    from offripp.planners.guided import GuidedPlanner

    return GuidedPlanner(path, moves=moves, iterations=iterations, seed=seed, episode_seed=episode_seed, task=task)


register_planner("guided", _guided)


def _waypoint(path: str, task: str | None = None, threads: int | None = None) -> Planner:
    """A waypoint network: a run folder or checkpoint in PyTorch, an exported ``.onnx`` file
    on onnxruntime (``threads`` intra-op threads, default 1; no torch needed)."""
    if task not in (None, "light"):
        raise ValueError(f"the waypoint planner plays the light task only, not {task!r}")
    network: WaypointNetwork
    if Path(path).suffix == ".onnx":
        if threads is not None and (not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be a whole number >= 1, got {threads!r}")
        network = OnnxWaypointNetwork(path, threads=threads or 1)
    elif threads is not None:
        raise ValueError("threads= sets onnxruntime's threads (waypoint:path=MODEL.onnx,threads=T); "
                         "a network in PyTorch uses torch's own thread setting")
    else:
        # Imported lazily, as catnipp: torch is only needed when a network runs in PyTorch.
        from offripp.planners.catnipp import TorchWaypointNetwork

        network = TorchWaypointNetwork(path)
    return WaypointPlanner(network, name=f"waypoint:{path}")


register_planner("waypoint", _waypoint)

# Offline-trained runs of either task; the planner refuses a run of the other task.
register_planner("offripp", _offripp, tasks=TASKS)
register_planner("bc", _bc, tasks=TASKS)

__all__ = ["parse_method_options", "split_method", "Planner", "GreedyPlanner", "RAOrPlanner", "RandomPlanner", "make_planner", "register_planner", "available_planners",
           "UnknownMethodError", "UnsupportedTaskError", "validate_method", "weights_path",
           "weights_digests"]
