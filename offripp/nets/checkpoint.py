"""Checkpoint files: atomic writes, clear errors for corrupt or foreign files.

A checkpoint is a ``torch.save`` dict with at least ``format`` (= CHECKPOINT_FORMAT),
``architecture`` (e.g. "catnipp-v1") and ``model`` (a state dict). Training checkpoints add
the optimizer, schedule, RNG states, counters and the config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from offripp.io import atomic_write

CHECKPOINT_FORMAT = "offripp-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt, or from another architecture."""


def save_checkpoint(payload: dict[str, Any], path: str | Path) -> Path:
    """Write ``payload`` atomically (:func:`offripp.io.atomic_write`: temporary file, fsync,
    rename, fsync of the folder). A crash mid-write leaves the previous file intact."""
    payload = {"format": CHECKPOINT_FORMAT, **payload}
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def load_checkpoint(path: str | Path, architecture: str | tuple[str, ...] | None = None) -> dict[str, Any]:
    """Read a checkpoint; raise CheckpointError naming the file if it is unusable or (given
    ``architecture``: one name or a tuple of accepted names) of another architecture."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)  # no code execution from files
    except Exception as err:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or truncated?): {err}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT or "model" not in payload:
        raise CheckpointError(f"{path}: not an offripp checkpoint")
    accepted = (architecture,) if isinstance(architecture, str) else architecture
    if accepted is not None and payload.get("architecture") not in accepted:
        expected = repr(accepted[0]) if len(accepted) == 1 else "one of " + ", ".join(map(repr, accepted))
        raise CheckpointError(f"{path}: checkpoint is for architecture {payload.get('architecture')!r}, "
                              f"expected {expected}")
    return payload


def training_finished(payload: dict[str, Any]) -> bool:
    """Whether a model checkpoint is the end of its training rather than an epoch checkpoint
    of a run that may have been killed (offline trainings write ``complete``). Checkpoints
    written before the flag existed carry none and count as finished: there is no telling."""
    return bool(payload.get("complete", True))


def load_model_state(model: torch.nn.Module, payload: dict[str, Any], path: str | Path) -> None:
    """Load ``payload['model']`` into ``model`` or raise CheckpointError naming the file."""
    try:
        model.load_state_dict(payload["model"])
    except (RuntimeError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: weights do not fit this network: {err}") from None
