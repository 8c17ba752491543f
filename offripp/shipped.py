"""Where the shipped policies live, in a source checkout and in an installed wheel.

offripp ships trained policies (the light expert and medium behaviours, the fruit3d PPO
snapshots, and later the offline-trained runs). In a checkout they sit in ``models/``; a
wheel carries the deployable ones as package data in ``offripp/shipped_models/`` (the same
layout; training states such as ``last.pt`` and ``log.csv`` stay in the repository, where
retraining needs them). The folder used is, in this order:

1. ``$OFFRIPP_MODELS_DIR``, when set: a folder laid out like ``models/`` (your own copy, or
   one on a robot's disk);
2. the checkout's ``models/``, when offripp runs from a source tree;
3. the installed package's ``offripp/shipped_models/``.

:func:`resolve_model_path` lets every weights argument (``catnipp:PATH``, ``bc:RUN``,
``offripp:RUN``, the collection behaviours) name a shipped policy from any working folder:
an existing path is used as given, ``expert`` / ``medium`` / ``fruit3d-expert`` name the
shipped policies, and a path under ``models/`` (as the documentation writes them) is looked
up in the models folder above.

The lowest layer: imports nothing of offripp (``setup.py`` reads :data:`DEPLOYABLE` from it).
"""

from __future__ import annotations

import os
from pathlib import Path

MODELS_ENV_VAR = "OFFRIPP_MODELS_DIR"
PACKAGE_MODELS = Path(__file__).resolve().parent / "shipped_models"
CHECKOUT_MODELS = Path(__file__).resolve().parents[1] / "models"

# What a wheel carries, as globs relative to models/: the policies that collection,
# evaluation and deployment play, and their model cards.
DEPLOYABLE: tuple[str, ...] = (
    "light/README.md", "light/catnipp-expert.pt", "light/catnipp-medium.pt", "light/medium/ep*.pt",
    "fruit3d/README.md", "fruit3d/ppo-ep*.pt",
    # Offline-trained run folders (models/offripp/NAME/, models/bc/NAME/): weights, config, card.
    "offripp/*/model.pt", "offripp/*/config.json", "offripp/*/README.md",
    "bc/*/model.pt", "bc/*/config.json", "bc/*/README.md",
    # A waypoint run's ONNX export: its torch-free planner (waypoint:models/bc/NAME/model.onnx).
    "bc/*/model.onnx",
)

# Short names for the shipped policies, usable wherever a weights path is expected.
NAMED_POLICIES: dict[str, str] = {
    "expert": "light/catnipp-expert.pt",
    "medium": "light/catnipp-medium.pt",
    "fruit3d-expert": "fruit3d/ppo-ep001440.pt",
}


class ShippedModelError(FileNotFoundError):
    """A shipped policy is not where the models folder should hold it."""


def models_dir() -> Path:
    """The folder the shipped policies are read from (see the module docstring)."""
    override = os.environ.get(MODELS_ENV_VAR)
    if override:
        path = Path(override).expanduser()
        if not path.is_dir():
            raise ShippedModelError(f"{MODELS_ENV_VAR}={override} is not a folder")
        return path
    if (CHECKOUT_MODELS / "light").is_dir():
        return CHECKOUT_MODELS
    return PACKAGE_MODELS


def shipped_model(relative: str | Path) -> Path:
    """The shipped file ``relative`` (e.g. ``light/catnipp-expert.pt``) in :func:`models_dir`;
    raises ShippedModelError naming the folder and the setting if it is not there."""
    folder = models_dir()
    path = folder / relative
    if not path.exists():
        raise ShippedModelError(
            f"shipped policy {relative} not found in {folder} (set {MODELS_ENV_VAR} to a folder laid out "
            "like the repository's models/, or install offripp from a wheel, which carries the policies)")
    return path


def resolve_model_path(path: str | Path) -> Path:
    """A weights file or run folder as a user names it: an existing path as given; a name
    of :data:`NAMED_POLICIES`; ``models/...`` looked up in :func:`models_dir`. Anything else
    is returned unchanged, so that the loader reports it as missing."""
    given = Path(path)
    if given.exists():
        return given
    text = str(path)
    if text in NAMED_POLICIES:
        return shipped_model(NAMED_POLICIES[text])
    parts = given.parts
    if len(parts) > 1 and parts[0] == "models":
        candidate = models_dir().joinpath(*parts[1:])
        if candidate.exists():
            return candidate
    return given
