"""The fast fruit3d env against its first implementation (offripp.bench.reference_fruit3d):
bit-identical observations, rewards, detections and info over many seeds, rules and steps,
and the pieces (lattice kernel rows, camera view, RMSE count) against their general forms."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from offripp.bench.reference_fruit3d import ReferenceFruit3DEnv
from offripp.envs.fruit3d import Fruit3DEnv, FruitWorld, pose_lattice, visible_voxels
from offripp.envs.fruit3d.belief import LatticeGP, UtilityBelief
from offripp.envs.fruit3d.sensor import FruitSensor, visible_flat
from offripp.envs.fruit3d.world import flat_index
from offripp.envs.light.gp import IncrementalGP


def assert_bit_identical(new: Any, ref: Any, where: str) -> None:
    """Equal down to the bytes: arrays by dtype, shape and content, scalars by type and value."""
    if isinstance(ref, dict):
        assert new.keys() == ref.keys(), where
        for key in ref:
            assert_bit_identical(new[key], ref[key], f"{where}[{key!r}]")
    elif isinstance(ref, (tuple, list)):
        assert type(new) is type(ref) and len(new) == len(ref), where
        for i, (a, b) in enumerate(zip(new, ref)):
            assert_bit_identical(a, b, f"{where}[{i}]")
    elif isinstance(ref, np.ndarray):
        assert isinstance(new, np.ndarray) and new.dtype == ref.dtype and new.shape == ref.shape, where
        assert new.tobytes() == ref.tobytes(), f"{where}: arrays differ"
    else:
        assert type(new) is type(ref), f"{where}: {type(new).__name__} vs {type(ref).__name__}"
        same = np.float64(new).tobytes() == np.float64(ref).tobytes() if isinstance(ref, float) else new == ref
        assert same, f"{where}: {new!r} vs {ref!r}"


def play_both(kwargs: dict, seeds, policy_seed: int = 0, turn_every: int = 3, max_steps: int | None = None) -> int:
    """Play the same episodes in both envs (one pair of envs for all seeds, so buffers are
    reused across resets) and compare everything after every reset and step; returns steps."""
    new, ref = Fruit3DEnv(**kwargs), ReferenceFruit3DEnv(**kwargs)
    steps = 0
    for seed in seeds:
        obs_new, info_new = new.reset(seed=seed)
        obs_ref, info_ref = ref.reset(seed=seed)
        assert_bit_identical((obs_new, info_new), (obs_ref, info_ref), f"seed {seed}, reset")
        rng = np.random.default_rng(policy_seed + seed)
        for t in range(max_steps or 10**6):
            mask = obs_ref["action_mask"]
            current = obs_ref["current_node"]
            # Turns on the spot now and then (yaw +1, -1 and back: exact duplicate poses too).
            turns = [j for j in np.flatnonzero(mask) if obs_ref["neighbors"][current, j] // 4 == current // 4]
            if t % turn_every == turn_every - 1 and turns:
                action = int(turns[t % len(turns)])
            else:
                action = int(rng.choice(np.flatnonzero(mask)))
            out_new, out_ref = new.step(action), ref.step(action)
            steps += 1
            assert_bit_identical(out_new, out_ref, f"seed {seed}, step {t}")
            assert_bit_identical(new.belief.gp.mean, ref.belief.gp.mean, f"seed {seed}, step {t}, lattice mean")
            assert_bit_identical(new.belief.gp.variance, ref.belief.gp.variance, f"seed {seed}, step {t}, variance")
            assert_bit_identical(new.belief.high_info, ref.belief.high_info, f"seed {seed}, step {t}, area")
            obs_ref = out_ref[0]
            if out_ref[2] or out_ref[3]:
                break
    return steps


@pytest.mark.parametrize("kwargs", [
    {"lattice_size": 6},
    {"lattice_size": 7, "layout": "grid", "step_cost": "graph", "turn_measures": False},
    {"lattice_size": 5, "step_cost": "always", "lattice_dtype": "float64", "budget": 4.0},
    {"lattice_size": 6, "sample_length": 0.05, "budget": 3.0, "beta": 0.5, "threshold": 0.3},
], ids=["default", "grid-graph-noturn", "float64-always", "dense-beta"])
def test_the_env_equals_its_reference_bit_for_bit(kwargs):
    steps = play_both({"budget_range": (2.0, 4.0), **kwargs}, seeds=range(4))
    assert steps > 60


def test_bit_identical_beyond_the_initial_capacity_and_across_resets():
    # sample_length 0.02: ~10 shots per move, past the 64 rows the buffers start with; the
    # grown buffers are then reused by the next, shorter episode.
    kwargs = {"lattice_size": 5, "budget": 4.0, "sample_length": 0.02, "turn_measures": False}
    steps = play_both(kwargs, seeds=[3, 4], turn_every=10**6, max_steps=12)
    env = Fruit3DEnv(**kwargs)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(12):
        obs = env.step(int(rng.choice(np.flatnonzero(obs["action_mask"]))))[0]
    assert env.belief.count > 64 and steps == 24


def test_bit_identical_at_the_paper_lattice():
    """A few steps at lattice 50 (500,000 poses), the size every paper-scale dataset uses."""
    assert play_both({"lattice_size": 50, "budget": 10.0}, seeds=[101], turn_every=2, max_steps=5) == 5


def test_reset_forgets_the_previous_episode():
    env = Fruit3DEnv(lattice_size=5, budget=3.0)
    env.reset(seed=0)
    for _ in range(6):
        env.step(int(np.flatnonzero(env.action_mask())[-1]))
    _, info = env.reset(seed=1)
    gp = env.belief.gp
    assert gp.count == 0 and info["cov_trace"] == env.belief.initial_trace == 500.0
    assert np.all(gp.mean == 0) and np.all(gp.variance == 1) and env.belief.high_info.all()
    assert info["fruits_detected"] == 0 and info["rmse"] == ReferenceFruit3DEnv.rmse.fget(env)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_lattice_kernel_rows_and_updates_equal_the_general_gp(dtype):
    size = 7
    lattice_gp = LatticeGP(size, length_scale=0.5, alpha=1e-10, dtype=dtype)
    general = IncrementalGP(pose_lattice(size), 0.5, 1e-10, dtype=dtype)
    np.testing.assert_array_equal(lattice_gp.targets, general.targets)
    rng = np.random.default_rng(0)
    # Integer and fractional yaws, points on and off the cube (the kernel is defined anywhere).
    points = np.column_stack([rng.uniform(-0.2, 1.2, (12, 3)), [0, 1, 2, 3, 1.5, 0.25, 3, 2, 0, 1, 2, 3]])
    np.testing.assert_array_equal(lattice_gp._matern_to_targets(points), general._matern_to_targets(points))
    for gp in (lattice_gp, general):
        gp.add(points, np.linspace(0.0, 0.3, len(points)))
    assert lattice_gp.count == general.count == 12
    for name in ("mean", "variance"):
        assert getattr(lattice_gp, name).tobytes() == getattr(general, name).tobytes(), name
    mean, var = lattice_gp.predict(points[:4])
    np.testing.assert_array_equal(mean, general.predict(points[:4])[0])
    np.testing.assert_array_equal(var, general.predict(points[:4])[1])


def test_belief_checks_its_lattice_size():
    with pytest.raises(ValueError, match="lattice size"):
        UtilityBelief(1)


@pytest.mark.parametrize("min_index", [0, 1])
def test_visible_flat_is_visible_voxels_in_order(min_index):
    rng = np.random.default_rng(1)
    corners = [np.zeros(3), np.full(3, 0.999), np.array([0.5, 0.0, 0.99])]
    for point in corners + list(rng.random((30, 3))):
        for yaw in range(4):
            expected = flat_index(visible_voxels(point, yaw, min_index))
            np.testing.assert_array_equal(visible_flat(point, yaw, min_index), expected)


def test_rmse_from_counts_equals_the_grid_formula():
    world = FruitWorld.sample(np.random.default_rng(5))
    sensor = FruitSensor(world)
    rng = np.random.default_rng(6)
    for _ in range(25):
        sensor.measure(rng.random(3), int(rng.integers(4)))
        diff = world.grid.astype(np.int64) - sensor.belief
        assert sensor.squared_error == int((diff * diff).sum())
        # Brute-force recounts of what the sensor says it saw.
        seen = sensor.belief.reshape(-1)
        assert sensor.tree_voxels_seen == int(np.count_nonzero(seen == 1))
        assert sensor.fruit_voxels_seen == int(np.count_nonzero(seen == 2))
