"""The offripp dataset format: a folder of shards plus a manifest.

Layout of a dataset folder ``DIR``::

    DIR/manifest.json        what the dataset is and which shards are finished (with SHA-256)
    DIR/shard-00000.npz      episodes [0, E), then shard-00001.npz episodes [E, 2E), ...

Each shard is a plain NumPy ``.npz`` (readable without offripp). Per-episode static data is
stored once, per-step data as flat arrays; ``*_offsets`` arrays (length count + 1) slice the
flat arrays: the rows of episode j are ``offsets[j]:offsets[j+1]``.

========================  ==========  =============================================================
key                       dtype       shape / meaning
========================  ==========  =============================================================
episode_index             int64       (E,) global episode number
episode_seed              int64       (E,) seed the instance and the behaviour were drawn from
budget                    float64     (E,) total budget
node_offsets              int64       (E+1,) into node_coords / pos_encoding
node_coords               float64     (N, 2) roadmap nodes; per episode row 0 = destination, 1 = start
pos_encoding              float16     (N, 32) Laplacian positional encoding (exact: the env
                                      quantises it to float16 precision)
field_offsets             int64       (E+1,) into field_means / field_sigmas
field_means, field_sigmas float64     (G, 2) ground-truth mixture (sigma = sqrt(variance))
step_offsets              int64       (E+1,) into the per-step arrays
action                    int8        (T,) neighbour slot chosen
node                      int16       (T,) node moved to
reward                    float64     (T,) reward received
behaviour_probs           float16     (T, k) the behaviour's action probabilities (zeros if none)
has_probs                 bool        (E,) whether behaviour_probs is meaningful for the episode
measurement_offsets       int64       (T+1,) into the measurement arrays, per step
measurement_points        float64     (M, 2) where each measurement was taken, in order
measurement_values        float64     (M,) the measured values
terminated, truncated     bool        (E,) how the episode ended (destination / step cap)
final_cov_trace           float64     (E,) Tr(P) at the end
final_rmse                float64     (E,) RMSE at the end
remaining_budget          float64     (E,) budget left at the end
========================  ==========  =============================================================

Optional arrays (:data:`OPTIONAL_SHARD_KEYS`), present only when the behaviour provides them
for every step of the shard; a shard without them is exactly what it was before they existed:

========================  ==========  =============================================================
solver_scores             float32     (T, k) a solver behaviour's (RAOr's) fantasised final Tr(P)
                                      of the best route it scored through each neighbour slot at
                                      s_t, NaN where it scored none (lower is better); in a
                                      labelled collection, the labeller's
solver_action             int8        (T,) the slot a labeller (CollectConfig.labeller) chose at
                                      s_t, which the executed ``action`` may differ from
========================  ==========  =============================================================

A transition t of an episode is (s_t, action[t], reward[t], s_{t+1}); s_0 is the reset
state. Observations are rebuilt exactly by replaying the episode: the instance (nodes, field,
budget) gives the roadmap and the prior, and each step applies the stored measurements.

Instance version (light): the manifest's ``field_order`` (and its ``config.env.field_order``)
says in which order the episodes' light fields were drawn from their seeds, "interleaved" (the
reference's, the default) or "blocked" (offripp's earlier order). A manifest without it was
written before the version existed: "blocked". The shards hold the fields themselves, so a
dataset of either order loads and replays the same; the order matters when a collection is
resumed (a folder of one order is never continued in the other) and for what the data is.

Task fruit3d (``manifest["task"] == "fruit3d"``; a manifest without ``task`` is light).
:class:`~offripp.envs.fruit3d.Fruit3DEnv` is deterministic given its reset seed and the
actions (world, budget and every per-step graph come from its seeded RNG), so a shard holds
only what the replay needs and what training and the replay's checks use:

========================  ==========  =============================================================
key                       dtype       shape / meaning
========================  ==========  =============================================================
episode_index             int64       (E,) global episode number
episode_seed              int64       (E,) the env's reset seed (and the behaviour's seed)
budget                    float64     (E,) total budget (drawn by the env; checked on replay)
step_offsets              int64       (E+1,) into the per-step arrays
action                    int8        (T,) action-node slot chosen (of 80)
node                      int8        (T,) action-node moved to (4 position slot + yaw)
reward                    float64     (T,) reward received (checked bit for bit on replay)
behaviour_probs           float16     (T, 80) the behaviour's action probabilities (zeros if none)
has_probs                 bool        (E,) whether behaviour_probs is meaningful for the episode
terminated, truncated     bool        (E,) how the episode ended (no affordable move / step cap)
final_detection_rate      float64     (E,) detected fruit voxels / fruit voxels at the end
final_cov_trace           float64     (E,) GP trace T over the high-information lattice at the end
remaining_budget          float64     (E,) budget left at the end
========================  ==========  =============================================================

Crash safety: a shard is written to a temporary file, fsynced, renamed, and only then entered
in the manifest (also written atomically) with its SHA-256 and size. A shard file that is not
in the manifest, or whose checksum does not match, is not part of the dataset.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from offripp.config import LEGACY_TASK
from offripp.io import atomic_write_bytes

DATASET_FORMAT = "offripp-dataset-v1"
MANIFEST = "manifest.json"

SHARD_KEYS = {
    "episode_index": np.int64, "episode_seed": np.int64, "budget": np.float64,
    "node_offsets": np.int64, "node_coords": np.float64, "pos_encoding": np.float16,
    "field_offsets": np.int64, "field_means": np.float64, "field_sigmas": np.float64,
    "step_offsets": np.int64, "action": np.int8, "node": np.int16, "reward": np.float64,
    "behaviour_probs": np.float16, "has_probs": np.bool_,
    "measurement_offsets": np.int64, "measurement_points": np.float64, "measurement_values": np.float64,
    "terminated": np.bool_, "truncated": np.bool_, "final_cov_trace": np.float64,
    "final_rmse": np.float64, "remaining_budget": np.float64,
}

FRUIT3D_SHARD_KEYS = {
    "episode_index": np.int64, "episode_seed": np.int64, "budget": np.float64, "step_offsets": np.int64,
    "action": np.int8, "node": np.int8, "reward": np.float64, "behaviour_probs": np.float16,
    "has_probs": np.bool_, "terminated": np.bool_, "truncated": np.bool_, "final_detection_rate": np.float64,
    "final_cov_trace": np.float64, "remaining_budget": np.float64,
}

# Arrays a shard holds only when its behaviour provides them (see the module docstring).
OPTIONAL_SHARD_KEYS: dict[str, dict[str, type]] = {
    "light": {"solver_scores": np.float32, "solver_action": np.int8}, "fruit3d": {}}

# The arrays of a shard per task (the manifest's "task"; absent = light, every dataset
# written before fruit3d existed).
TASK_SHARD_KEYS: dict[str, dict[str, type]] = {"light": SHARD_KEYS, "fruit3d": FRUIT3D_SHARD_KEYS}


def manifest_task(manifest: dict[str, Any]) -> str:
    """The task of a dataset from its manifest (light when it names none: written before fruit3d)."""
    task = manifest.get("task", LEGACY_TASK)
    if task not in TASK_SHARD_KEYS:
        raise DatasetError(f"the manifest names an unknown task {task!r} (known: {', '.join(TASK_SHARD_KEYS)})")
    return task


def manifest_field_order(manifest: dict[str, Any]) -> str:
    """The draw order of a light dataset's fields (the instances' version,
    :mod:`offripp.envs.light.field`): the manifest's ``field_order``, else its config's
    ``env.field_order``, else "blocked" (every dataset collected before the version existed)."""
    order = manifest.get("field_order")
    if order is None:
        config = manifest.get("config")
        env = config.get("env") if isinstance(config, dict) else None
        order = env.get("field_order", "blocked") if isinstance(env, dict) else "blocked"
    if order not in ("interleaved", "blocked"):
        raise DatasetError(f"the manifest names an unknown field order {order!r} (known: interleaved, blocked)")
    return order


class DatasetError(ValueError):
    """A dataset folder, manifest or shard is missing, corrupt or inconsistent."""


# How closely a replayed reward or final metric must match the stored one. Not bit for bit:
# a dataset collected on one machine must replay on another, whose BLAS may round its
# kernels differently (the light GP is float64; fruit3d's lattice arrays are float32, and
# its trace ratio amplifies their rounding to ~1e-7). File damage is caught by the SHA-256
# of every shard; these checks catch a different env (code or configuration).
REPLAY_TOLERANCE = {"light": 1e-9, "fruit3d": 1e-6}


def replay_matches(replayed: float, stored: float, task: str) -> bool:
    """Whether a replayed value equals the stored one within the task's tolerance, relative
    to max(|stored|, 1)."""
    return abs(float(replayed) - float(stored)) <= REPLAY_TOLERANCE[task] * max(abs(float(stored)), 1.0)


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def _shard_dtypes(arrays: dict[str, np.ndarray], task: str) -> dict[str, type]:
    """The dtype of every array a shard of ``task`` holds: the required ones and the optional
    ones present in ``arrays``."""
    optional = {key: dtype for key, dtype in OPTIONAL_SHARD_KEYS[task].items() if key in arrays}
    return {**TASK_SHARD_KEYS[task], **optional}


def write_shard(path: Path, arrays: dict[str, np.ndarray], task: str = "light") -> tuple[str, int]:
    """Atomically write one shard of ``task``; returns (sha256, bytes)."""
    keys = TASK_SHARD_KEYS[task]
    missing = set(keys) - set(arrays)
    if missing:
        raise ValueError(f"shard is missing arrays: {sorted(missing)}")
    keys = _shard_dtypes(arrays, task)
    buffer = io.BytesIO()
    np.savez(buffer, **{key: np.asarray(arrays[key], dtype=keys[key]) for key in keys})
    data = buffer.getvalue()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest(), len(data)


def read_manifest(directory: Path) -> dict[str, Any]:
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{directory}: not a dataset (no {MANIFEST})")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: corrupt manifest ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{path}: not an {DATASET_FORMAT} manifest")
    return manifest


def write_manifest(directory: Path, manifest: dict[str, Any]) -> None:
    atomic_write_bytes(Path(directory) / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())


def load_shard(directory: Path, entry: dict[str, Any], verify: bool = True,
               task: str = "light") -> dict[str, np.ndarray]:
    """Read a shard of ``task`` listed in the manifest; with ``verify`` check size, checksum
    and structure. Raises DatasetError naming the shard on any problem, never returns partial data."""
    path = Path(directory) / entry["file"]
    if not path.is_file():
        raise DatasetError(f"{path}: shard listed in the manifest is missing")
    data = path.read_bytes()
    if verify:
        if len(data) != entry["bytes"]:
            raise DatasetError(f"{path}: truncated or resized shard ({len(data)} bytes, manifest says {entry['bytes']})")
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise DatasetError(f"{path}: checksum mismatch (corrupt shard)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except Exception as err:  # zipfile/numpy raise several types on damaged archives
        raise DatasetError(f"{path}: unreadable shard ({err})") from None
    check_shard_structure(arrays, entry, path, task)
    return arrays


def check_shard_structure(arrays: dict[str, np.ndarray], entry: dict[str, Any], path: Path,
                          task: str = "light") -> None:
    """Consistency of offsets, shapes and dtypes; raises DatasetError naming the shard."""
    def fail(message: str) -> None:
        raise DatasetError(f"{path}: {message}")

    keys = TASK_SHARD_KEYS[task]
    missing = set(keys) - set(arrays)
    if missing:
        fail(f"missing arrays {sorted(missing)}")
    for key, dtype in _shard_dtypes(arrays, task).items():
        if arrays[key].dtype != np.dtype(dtype):
            fail(f"array {key} has dtype {arrays[key].dtype}, expected {np.dtype(dtype)}")
    if "solver_action" in arrays and arrays["solver_action"].shape != arrays["action"].shape:
        fail(f"solver_action has shape {arrays['solver_action'].shape}, expected the action shape "
             f"{arrays['action'].shape}")
    if "solver_scores" in arrays and arrays["solver_scores"].shape != arrays["behaviour_probs"].shape:
        fail(f"solver_scores has shape {arrays['solver_scores'].shape}, "
             f"expected the behaviour_probs shape {arrays['behaviour_probs'].shape}")
    start, stop = entry["episodes"]
    count = stop - start
    if len(arrays["episode_index"]) != count or not np.array_equal(arrays["episode_index"], np.arange(start, stop)):
        fail(f"episode indices do not match the manifest range [{start}, {stop})")
    _STRUCTURE_CHECKS[task](arrays, entry, count, fail)


def _check_light_structure(arrays: dict[str, np.ndarray], entry: dict[str, Any], count: int, fail) -> None:
    """The per-episode, per-node, per-step and per-measurement lengths of a light shard."""
    for offsets, rows in (("node_offsets", ["node_coords", "pos_encoding"]),
                          ("field_offsets", ["field_means", "field_sigmas"]),
                          ("step_offsets", ["action", "node", "reward", "behaviour_probs"])):
        o = arrays[offsets]
        if len(o) != count + 1 or o[0] != 0 or np.any(np.diff(o) < 0):
            fail(f"{offsets} is not a valid offset array for {count} episodes")
        for key in rows:
            if len(arrays[key]) != o[-1]:
                fail(f"{key} has {len(arrays[key])} rows, {offsets} says {o[-1]}")
    m = arrays["measurement_offsets"]
    if len(m) != len(arrays["action"]) + 1 or m[0] != 0 or np.any(np.diff(m) < 0) \
            or len(arrays["measurement_points"]) != m[-1] or len(arrays["measurement_values"]) != m[-1]:
        fail("measurement offsets are inconsistent with the measurement arrays")
    for key in ("episode_seed", "budget", "has_probs", "terminated", "truncated", "final_cov_trace",
                "final_rmse", "remaining_budget"):
        if len(arrays[key]) != count:
            fail(f"{key} has {len(arrays[key])} entries, expected {count}")
    if int(arrays["step_offsets"][-1]) != entry.get("transitions", arrays["step_offsets"][-1]):
        fail("transition count differs from the manifest")


def _check_fruit3d_structure(arrays: dict[str, np.ndarray], entry: dict[str, Any], count: int, fail) -> None:
    """The per-episode and per-step lengths of a fruit3d shard (see the module docstring)."""
    o = arrays["step_offsets"]
    if len(o) != count + 1 or o[0] != 0 or np.any(np.diff(o) < 0):
        fail(f"step_offsets is not a valid offset array for {count} episodes")
    for key in ("action", "node", "reward", "behaviour_probs"):
        if len(arrays[key]) != o[-1]:
            fail(f"{key} has {len(arrays[key])} rows, step_offsets says {o[-1]}")
    for key in ("episode_seed", "budget", "has_probs", "terminated", "truncated", "final_detection_rate",
                "final_cov_trace", "remaining_budget"):
        if len(arrays[key]) != count:
            fail(f"{key} has {len(arrays[key])} entries, expected {count}")
    if int(o[-1]) != entry.get("transitions", o[-1]):
        fail("transition count differs from the manifest")


# The per-task part of check_shard_structure.
_STRUCTURE_CHECKS = {"light": _check_light_structure, "fruit3d": _check_fruit3d_structure}
