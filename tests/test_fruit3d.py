"""The 3D fruit-identification environment against independent facts: the spec's hand
numbers for the camera, hand-made worlds, slow textbook GP formulas, brute-force recounts."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import offripp.envs  # noqa: F401  (registers the Gymnasium ids)
from offripp.envs.fruit3d import (
    ActionGraph,
    Fruit3DEnv,
    FruitSensor,
    FruitWorld,
    half_width,
    view_offsets,
    visible_voxels,
)
from offripp.envs.fruit3d.world import tree_columns
from offripp.envs.light.gp import IncrementalGP
from offripp.planners import GreedyPlanner

SMALL = 4  # lattice points per axis in most tests: 4^3 x 4 = 256 poses
YAW_COST = 0.05
# Hand table of the spec (§3): half-width of the view square at forward offset f = 0..11.
WIDTHS = [1, 2, 4, 5, 7, 8, 10, 11, 11, 11, 11, 11]


# ---------------------------------------------------------------- independent references
def ref_view(point, yaw, min_index=0):
    """Set of voxel triples seen from ``point`` with ``yaw``, written from the spec's table:
    at forward offset f a (2 w + 1)^2 square; F/R forward offsets 0..11, B/L 1..12."""
    c = [min(int(math.floor(50 * v)), 49) for v in point[:3]]
    seen = set()
    for f, w in enumerate(WIDTHS):
        for s in range(-w, w + 1):
            for v in range(-w, w + 1):
                if yaw == 0:
                    d = (s, f, v)
                elif yaw == 1:
                    d = (s, -(f + 1), v)
                elif yaw == 2:
                    d = (-(f + 1), s, v)
                else:
                    d = (f, s, v)
                voxel = (c[0] + d[0], c[1] + d[1], c[2] + d[2])
                if all(min_index <= i <= 49 for i in voxel):
                    seen.add(voxel)
    return seen


def ref_fruit_voxels(world):
    return {tuple(int(i) for i in v) for v in np.argwhere(world.grid == 2)}


def ref_lattice(size):
    axis = [i / (size - 1) for i in range(size)]
    return np.array([(x, y, z, yaw) for x in axis for y in axis for z in axis for yaw in range(4)])


def ref_matern(a, b, length_scale=0.5):
    out = np.empty((len(a), len(b)))
    for i in range(len(a)):
        r = np.sqrt(((b - a[i]) ** 2).sum(axis=1)) / length_scale
        out[i] = (1.0 + math.sqrt(3.0) * r) * np.exp(-math.sqrt(3.0) * r)
    return out


def ref_gp(X, y, targets, alpha=1e-10):
    """Textbook posterior (scikit-learn's formulas): K + alpha I, Cholesky, mean, variance."""
    if len(X) == 0:
        return np.zeros(len(targets)), np.ones(len(targets))
    K = ref_matern(X, X) + alpha * np.eye(len(X))
    Ks = ref_matern(X, targets)
    L = np.linalg.cholesky(K)
    weights = np.linalg.solve(L.T, np.linalg.solve(L, y))
    v = np.linalg.solve(L, Ks)
    return Ks.T @ weights, np.maximum(1.0 - (v * v).sum(axis=0), 0.0)


def ref_trace(mean, var, threshold=0.4, beta=1.0):
    return float(var[mean + beta * np.sqrt(var) >= threshold].sum())


def ref_path_points(positions, spacing=0.2):
    """Points at arc length spacing, 2 spacing, ... strictly before the end of a 3-D
    polyline, with the index of the segment each lies on."""
    positions = np.asarray(positions, dtype=float)
    seg = np.sqrt(((positions[1:] - positions[:-1]) ** 2).sum(axis=1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    points, owners = [], []
    k = 1
    while spacing * k < cum[-1] - 1e-12:
        s = spacing * k
        e = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        points.append(positions[e] + (s - cum[e]) / seg[e] * (positions[e + 1] - positions[e]))
        owners.append(e)
        k += 1
    return np.array(points).reshape(-1, 3), owners


def random_rollout(env, seed, policy_seed=0, max_steps=None, record=None):
    """Random allowed actions until the episode ends; returns (actions, rewards, infos)."""
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(policy_seed)
    actions, rewards, infos = [], [], [info]
    while True:
        if record is not None:
            record(env, obs)
        action = int(rng.choice(np.flatnonzero(obs["action_mask"])))
        obs, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated or (max_steps and len(actions) >= max_steps):
            return actions, rewards, infos


def voxel_centre(ix, iy, iz):
    return ((ix + 0.5) / 50, (iy + 0.5) / 50, (iz + 0.5) / 50)


def slot_to(env, node):
    """The slot of the current node's neighbour row that leads to action-node ``node``."""
    return int(np.flatnonzero(env.graph.neighbors[env.current_node] == node)[0])


# ---------------------------------------------------------------- camera
def test_half_width_matches_the_spec_table():
    assert [half_width(f) for f in range(12)] == WIDTHS
    assert [min(11, (3 * f + 2) // 2) for f in range(12)] == WIDTHS


@pytest.mark.parametrize("yaw", range(4))
def test_pyramid_shape_per_facing(yaw):
    offsets = view_offsets(yaw)
    assert len({tuple(o) for o in offsets}) == len(offsets) == 3836
    # 9 + 25 + 81 + 121 + 225 + 289 + 441 + 5 * 529 = 3836 (sum of (2 w + 1)^2)
    assert sum((2 * w + 1) ** 2 for w in WIDTHS) == 3836
    axis, sign = [(1, 1), (1, -1), (0, -1), (0, 1)][yaw]
    along = offsets[:, axis] * sign
    expected_range = range(0, 12) if sign > 0 else range(1, 13)
    assert sorted(set(along.tolist())) == list(expected_range)
    for f, w in enumerate(WIDTHS):
        depth = f if sign > 0 else f + 1
        cross = offsets[along == depth]
        assert len(cross) == (2 * w + 1) ** 2
        assert np.abs(cross[:, 1 - axis]).max() == w and np.abs(cross[:, 2]).max() == w
    own_voxel = bool(np.any(np.all(offsets == 0, axis=1)))
    assert own_voxel == (sign > 0)  # F/R include the camera voxel, B/L do not


@pytest.mark.parametrize("yaw", range(4))
def test_interior_and_corner_voxel_counts(yaw):
    assert len(visible_voxels(np.array(voxel_centre(25, 25, 25)), yaw)) == 3836
    assert {tuple(v) for v in visible_voxels(np.array([0.3, 0.62, 0.41]), yaw)} == ref_view((0.3, 0.62, 0.41), yaw)
    # The start corner: the spec measured 863 voxels with the reference's 1..49 clipping,
    # sum_{f>=1} w(f)^2; with index 0 visible it is sum_f (w(f) + 1)^2 = 1060.
    corner = np.zeros(3)
    if yaw in (0, 3):
        assert len(visible_voxels(corner, yaw, min_index=1)) == 863 == sum(w * w for w in WIDTHS[1:])
        assert len(visible_voxels(corner, yaw)) == 1060 == sum((w + 1) ** 2 for w in WIDTHS)
    else:  # looking out of the cube
        assert len(visible_voxels(corner, yaw)) == 0


def hand_world():
    """No trees; single fruits in chosen voxels around a camera in voxel (10, 10, 10)."""
    fruit_voxels = [
        (10, 10, 10),  # the camera voxel: F and R see it, B and L do not
        (10, 21, 10),  # +y, f = 11, on the axis: F sees it
        (10, 22, 10),  # +y, f = 12: beyond F's reach
        (12, 11, 10),  # +y f = 1, |dx| = 2 = w(1): F sees it
        (13, 11, 10),  # +y f = 1, |dx| = 3 > w(1): not seen
        (11, 9, 11),   # -y: B's first layer (w = 1); F does not see it
        (10, 0, 10),   # -y, 10 back, on y index 0 (invisible in the reference), |.| <= w(9) = 11
        (30, 30, 30),  # far away
    ]
    return FruitWorld.build(np.empty((0, 2)), np.empty(0), [voxel_centre(*v) for v in fruit_voxels]), fruit_voxels


def test_hand_world_views():
    world, fruits = hand_world()
    camera = np.array(voxel_centre(10, 10, 10))
    expected = {
        0: {(10, 10, 10), (10, 21, 10), (12, 11, 10)},
        1: {(11, 9, 11), (10, 0, 10)},
        2: set(),
        # +x: (12, 11, 10) at f = 2, (13, 11, 10) at f = 3 (|dy| = 1 <= 5), (11, 9, 11) at
        # f = 1 (|dy| = |dz| = 1 <= 2); the +y axis fruits lie 11 sideways at f = 0.
        3: {(10, 10, 10), (12, 11, 10), (13, 11, 10), (11, 9, 11)},
    }
    for yaw, seen in expected.items():
        sensor = FruitSensor(world)
        shot = sensor.measure(camera, yaw)
        got = {tuple(int(i) for i in np.unravel_index(f, (50, 50, 50))) for f in shot.fruit_voxels}
        assert got == seen, yaw
        assert shot.fruit_count == shot.new_fruit_voxels == len(seen)
        assert sensor.measure(camera, yaw).new_fruit_voxels == 0  # already seen
    reference_sensor = FruitSensor(world, min_index=1)
    seen = {tuple(int(i) for i in np.unravel_index(f, (50, 50, 50)))
            for f in reference_sensor.measure(camera, 1).fruit_voxels}
    assert seen == {(11, 9, 11)}  # the reference cannot see the y = 0 plane


def test_hand_world_episode_utilities_and_detection():
    world, fruits = hand_world()
    env = Fruit3DEnv(lattice_size=SMALL, budget=5.0, world=world)
    obs, info = env.reset(seed=0)
    assert info["fruit_voxels"] == info["fruits_sampled"] == 8
    # From the start corner, voxel (0, 0, 0): turning to +x (node 3 = slot 0, yaw 3; row
    # entry 3) looks along x with |dy|, |dz| <= w(f): it sees (10, 10, 10) (f = 10),
    # (11, 9, 11) (f = 11) and (10, 0, 10) (f = 10, y = 0), 3 of 8 fruit voxels.
    obs, reward, terminated, truncated, info = env.step(3)
    assert info["pose"] == (0.0, 0.0, 0.0, 3.0) and info["remaining_budget"] == pytest.approx(5.0 - YAW_COST)
    assert info["fruits_detected"] == info["new_fruit_voxels"] == 3
    assert info["detection_rate"] == info["detection_rate_reference"] == 3 / 8
    assert env.measurement_utilities.tolist() == [3 / 8]
    assert info["reward_exploitation"] == pytest.approx(0.03)
    # Back to +y (node 0, row entry 0): (10, 10, 10) and (11, 9, 11) again, nothing new.
    obs, reward, terminated, truncated, info = env.step(0)
    assert info["new_fruit_voxels"] == 0 and env.measurement_utilities.tolist() == [3 / 8, 2 / 8]
    # Then a random episode on the same world: the bookkeeping against the reference view.
    actions, rewards, infos = random_rollout(env, seed=3)
    truth = ref_fruit_voxels(world)
    seen = set()
    for pose, utility in zip(env.measurement_poses, env.measurement_utilities):
        view = ref_view(pose[:3], int(pose[3])) & truth
        assert utility == pytest.approx(len(view) / len(truth))
        seen |= view
    assert infos[-1]["fruits_detected"] == len(seen)
    assert infos[-1]["fruit_voxels"] == len(truth) == len(fruits)


# ---------------------------------------------------------------- world
def test_grid_layout_corners_and_columns():
    world = FruitWorld.sample(np.random.default_rng(5), "grid")
    assert len(world.tree_corners) == 25
    np.testing.assert_allclose(np.unique(world.tree_corners), [0.099, 0.297, 0.495, 0.693, 0.891], atol=1e-12)
    for corner, height in zip(world.tree_corners, world.tree_heights):
        ix, iy = tree_columns(corner)
        assert len(ix) == 9
        top = int(math.floor(50 * height))
        column = world.grid[ix[0], iy[0]]
        assert np.all(column[:top] >= 1) and np.all(column[top + 1:] == 0)


def test_random_world_rules():
    rng = np.random.default_rng(11)
    world = FruitWorld.sample(rng, "random")
    assert len(world.tree_corners) == 25 and world.layout == "random"
    pitch = 0.99 / 50
    np.testing.assert_allclose(world.tree_corners / pitch, np.round(world.tree_corners / pitch), atol=1e-9)
    assert np.all((world.tree_heights >= 0.2) & (world.tree_heights < 0.99))
    assert 200 <= world.num_sampled <= 249
    assert world.num_sampled - 25 < world.num_fruits < world.num_sampled  # floor(w_i N) per tree
    # Independent tree-voxel recount: columns with centres strictly inside the square.
    expected = np.zeros((50, 50, 50), dtype=bool)
    for (cx, cy), h in zip(world.tree_corners, world.tree_heights):
        for i in range(50):
            for j in range(50):
                if cx < (i + 0.5) / 50 < cx + 0.06 and cy < (j + 0.5) / 50 < cy + 0.06:
                    expected[i, j, : int(math.floor(50 * h))] = True
    fruit = world.grid == 2
    assert np.array_equal((world.grid == 1) | (fruit & expected), expected)
    # Every fruit lies in its tree's (clipped) square and below its top.
    owner_ok = np.zeros(len(world.fruit_positions), dtype=bool)
    for (cx, cy), h in zip(world.tree_corners, world.tree_heights):
        p = world.fruit_positions
        owner_ok |= ((p[:, 0] >= cx) & (p[:, 0] < cx + 0.06) & (p[:, 1] >= cy) & (p[:, 1] < cy + 0.06)
                     & (p[:, 2] < h))
    assert owner_ok.all()
    assert {tuple(v) for v in np.floor(world.fruit_positions * 50).astype(int)} == ref_fruit_voxels(world)
    again = FruitWorld.sample(np.random.default_rng(11), "random")
    assert np.array_equal(again.grid, world.grid) and np.array_equal(again.fruit_positions, world.fruit_positions)


def test_world_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one fruit"):
        FruitWorld.build(np.empty((0, 2)), np.empty(0), np.empty((0, 3)))
    with pytest.raises(ValueError, match="unit cube"):
        FruitWorld.build(np.empty((0, 2)), np.empty(0), [(0.5, 1.0, 0.5)])
    with pytest.raises(ValueError, match="corners"):
        FruitWorld.build(np.zeros((2, 2)), np.ones(3) * 0.5, [(0.5, 0.5, 0.5)])
    with pytest.raises(ValueError, match="layout"):
        FruitWorld.sample(np.random.default_rng(0), "groves")


# ---------------------------------------------------------------- graph, budget, masks
def test_graph_neighbour_order_and_costs():
    rng = np.random.default_rng(2)
    centre = np.array([0.05, 0.5, 0.97])
    graph = ActionGraph.sample(rng, centre, current_slot=7)
    np.testing.assert_array_equal(graph.positions[7], centre)
    others = np.delete(graph.positions, 7, axis=0)
    r = np.sqrt(((others - centre) ** 2).sum(axis=1))
    assert np.all((r > 0.1) & (r < 0.3)) and np.all((others >= 0) & (others < 1))
    for node in range(80):
        slot, yaw = divmod(node, 4)
        d = np.sqrt(((graph.positions - graph.positions[slot]) ** 2).sum(axis=1))
        order = [slot] + [int(i) for i in np.argsort(d, kind="stable") if i != slot]
        assert graph.neighbors[node].tolist() == [4 * m + o for m in order for o in range(4)]
        costs = graph.cost_from(node)
        for target in (0, 5, 4 * slot + (yaw + 1) % 4, node, 79):
            t_slot, t_yaw = divmod(target, 4)
            expected = float(np.linalg.norm(graph.positions[t_slot] - graph.positions[slot]))
            expected += YAW_COST if t_yaw != yaw else 0.0
            assert costs[target] == pytest.approx(expected, abs=1e-12)


def test_budget_masks_and_termination_over_random_rollouts():
    env = Fruit3DEnv(lattice_size=SMALL, budget_range=(1.0, 2.5))

    def check(env, obs):
        cur = obs["current_node"]
        poses = env.graph.poses
        row = obs["neighbors"][cur]
        dist = np.sqrt(((poses[row, :3] - poses[cur, :3]) ** 2).sum(axis=1))
        cost = dist + YAW_COST * (poses[row, 3] != poses[cur, 3])
        expected_mask = (env.remaining_budget - cost >= 0) & (row != cur)
        np.testing.assert_array_equal(obs["action_mask"], expected_mask.astype(np.int8))
        np.testing.assert_allclose(obs["budget_feature"][row, 0], (env.remaining_budget - cost) / 10, atol=1e-6)
        assert obs["action_mask"][cur % 4] == 0  # slot (0-th position, own yaw) = staying
        assert env.observation_space.contains(obs)

    for seed in range(6):
        actions, rewards, infos = random_rollout(env, seed, policy_seed=seed, record=check)
        budgets = [info["remaining_budget"] for info in infos]
        assert min(budgets) >= 0.0
        assert all(b1 <= b0 for b0, b1 in zip(budgets, budgets[1:]))
        assert infos[-1]["success"] and infos[-1]["remaining_budget"] < YAW_COST
        assert not infos[-1]["action_mask"].any()
        assert not any(info["invalid_action"] for info in infos)
        with pytest.raises(RuntimeError, match="over"):
            env.step(0)


def test_turns_and_moves_measure_as_specified():
    env = Fruit3DEnv(lattice_size=SMALL, budget=4.0)
    obs, info = env.reset(seed=21)
    rng = np.random.default_rng(4)
    positions, move_owner_yaws, shots = [env.pose[:3].copy()], [], []
    count = 0
    for step in range(40):
        cur = env.current_node
        slot = cur // 4
        if step % 3 == 1:  # a yaw-only turn
            target = 4 * slot + (cur % 4 + 1 + int(rng.integers(3))) % 4
        else:  # a move to another position
            target = 4 * int(rng.choice([s for s in range(20) if s != slot])) + int(rng.integers(4))
        action = slot_to(env, target)
        if not obs["action_mask"][action]:
            break
        before = env.remaining_budget
        expected_cost = env.graph.cost(cur, target)
        obs, reward, terminated, truncated, info = env.step(action)
        assert before - info["remaining_budget"] == pytest.approx(expected_cost, abs=1e-12)
        taken = env.measurement_poses[count:]
        count = len(env.measurement_poses)
        if target // 4 == slot:
            assert expected_cost == pytest.approx(YAW_COST)
            assert len(taken) == 1
            np.testing.assert_array_equal(taken[0], np.append(positions[-1], target % 4))
        else:
            positions.append(env.pose[:3].copy())
            move_owner_yaws.append(target % 4)
            shots.extend(taken)
        if terminated or truncated:
            break
    expected, owners = ref_path_points(np.array(positions))
    shots = np.array(shots).reshape(-1, 4)
    assert len(shots) == len(expected) > 5
    np.testing.assert_allclose(shots[:, :3], expected, atol=1e-9)
    np.testing.assert_array_equal(shots[:, 3], [move_owner_yaws[e] for e in owners])


def test_invalid_actions():
    env = Fruit3DEnv(lattice_size=SMALL, budget=3.0)
    obs, _ = env.reset(seed=1)
    stay = int(np.flatnonzero(obs["neighbors"][obs["current_node"]] == obs["current_node"])[0])
    obs2, reward, terminated, truncated, info = env.step(stay)
    assert reward == -1.0 and info["invalid_action"] and not terminated and not truncated
    assert info["remaining_budget"] == 3.0 and info["num_measurements"] == 0
    np.testing.assert_array_equal(obs2["node_features"], obs["node_features"])
    strict = Fruit3DEnv(lattice_size=SMALL, budget=3.0, invalid_action="raise")
    obs, _ = strict.reset(seed=1)
    with pytest.raises(ValueError, match="masked"):
        strict.step(stay)
    with pytest.raises(ValueError, match="masked"):
        strict.step(80)


def test_truncation_by_step_cap_has_no_terminal_term():
    env = Fruit3DEnv(lattice_size=SMALL, budget=10.0, max_steps=3)
    actions, rewards, infos = random_rollout(env, seed=2)
    assert len(actions) == 3 and infos[-1]["steps"] == 3
    assert infos[-1]["reward_terminal"] == 0.0 and not infos[-1]["success"]


# ---------------------------------------------------------------- GP, reward, detection
@pytest.mark.parametrize("dtype, atol", [("float64", 1e-9), ("float32", 2e-5)])
def test_gp_lattice_and_node_features_match_textbook_posterior(dtype, atol):
    size = 5
    env = Fruit3DEnv(lattice_size=size, budget=10.0, lattice_dtype=dtype)
    lattice = ref_lattice(size)
    np.testing.assert_allclose(env.belief.lattice, lattice, atol=1e-15)
    obs, info = env.reset(seed=8)
    assert info["cov_trace"] == len(lattice) == 500  # T0: prior std 1 everywhere
    rng = np.random.default_rng(8)
    t_prev = float(len(lattice))
    for step in range(15):
        cur = env.current_node
        if step % 5 in (2, 4):  # turn +1, back, +1 again: the third look repeats the first
            action = slot_to(env, 4 * (cur // 4) + (cur % 4 + 1) % 4)
        elif step % 5 == 3:
            action = slot_to(env, 4 * (cur // 4) + (cur % 4 + 3) % 4)
        else:
            action = int(rng.choice(np.flatnonzero(obs["action_mask"])))
        detected_before = env.fruits_detected
        obs, reward, terminated, truncated, info = env.step(action)
        X, y = env.measurement_poses, env.measurement_utilities
        _, first = np.unique(X, axis=0, return_index=True)
        keep = np.sort(first)
        mean, var = ref_gp(X[keep], y[keep], lattice)
        np.testing.assert_allclose(env.belief.gp.mean, mean, atol=atol)
        np.testing.assert_allclose(env.belief.gp.variance, var, atol=atol)
        t_new = ref_trace(mean, var)
        assert info["cov_trace"] == pytest.approx(t_new, abs=atol * len(lattice))
        node_mean, node_var = ref_gp(X[keep], y[keep], env.graph.poses)
        np.testing.assert_allclose(obs["node_features"][:, 4], node_mean, atol=1e-6)
        np.testing.assert_allclose(obs["node_features"][:, 5], np.sqrt(node_var), atol=1e-6)
        np.testing.assert_allclose(obs["node_features"][:, :4], env.graph.poses, atol=1e-7)
        new = env.fruits_detected - detected_before
        expected_reward = max(0.0, (t_prev - t_new) / t_prev) + new / 100
        assert reward == pytest.approx(expected_reward, abs=1e-4 if dtype == "float32" else 1e-9)
        t_prev = t_new
    assert env.belief.skipped_duplicates == 3
    # Skipping the duplicate is the same posterior up to O(alpha): the full textbook GP
    # with the duplicates included agrees.
    full_mean, full_var = ref_gp(X, y, lattice)
    np.testing.assert_allclose(full_mean, mean, atol=1e-6)
    np.testing.assert_allclose(full_var, var, atol=1e-6)


# The dimension-agnostic IncrementalGP itself (2-D float64 is covered by tests/test_gp.py).
@pytest.mark.parametrize("dtype, atol", [(np.float64, 1e-9), (np.float32, 1e-4)])
def test_4d_incremental_gp_beyond_initial_capacity(dtype, atol):
    rng = np.random.default_rng(0)
    targets = np.column_stack([rng.random((150, 3)), rng.integers(0, 4, 150)])
    X = np.column_stack([rng.random((70, 3)), rng.integers(0, 4, 70)])  # > 64: the buffers grow
    y = np.sin(3 * X[:, 0]) * X[:, 2] + 0.1 * X[:, 3]
    gp = IncrementalGP(targets, length_scale=0.5, dtype=dtype)
    assert gp.mean.dtype == dtype and gp.variance.dtype == dtype
    for i in range(0, 70, 7):
        gp.add(X[i : i + 7], y[i : i + 7])
    assert gp.count == 70 and gp._proj.dtype == dtype
    mean, var = ref_gp(X, y, targets)
    np.testing.assert_allclose(gp.mean, mean, atol=atol)
    np.testing.assert_allclose(gp.variance, var, atol=atol)
    queries = np.column_stack([rng.random((30, 3)), rng.integers(0, 4, 30)])
    q_mean, q_var = gp.predict(queries)
    ref_mean, ref_var = ref_gp(X, y, queries)
    assert q_mean.dtype == np.float64
    np.testing.assert_allclose(q_mean, ref_mean, atol=1e-8)
    np.testing.assert_allclose(q_var, ref_var, atol=1e-8)


def test_gp_prior_predict_and_bad_arguments():
    gp = IncrementalGP(np.zeros((3, 4)), dtype=np.float32)
    mean, var = gp.predict(np.ones((2, 4)))
    np.testing.assert_array_equal(mean, 0.0)
    np.testing.assert_array_equal(var, 1.0)
    with pytest.raises(ValueError, match="dtype"):
        IncrementalGP(np.zeros((3, 4)), dtype=np.float16)
    with pytest.raises(ValueError, match="shape"):
        IncrementalGP(np.zeros(3))


def test_detection_rate_monotone_and_recounted():
    env = Fruit3DEnv(lattice_size=SMALL, budget=6.0)
    actions, rewards, infos = random_rollout(env, seed=101)
    rates = [info["detection_rate"] for info in infos]
    assert rates[0] == 0.0 and all(b >= a for a, b in zip(rates, rates[1:])) and rates[-1] > 0.1
    truth = ref_fruit_voxels(env.world)
    seen = set()
    for pose in env.measurement_poses:
        seen |= ref_view(pose[:3], int(pose[3])) & truth
    last = infos[-1]
    assert last["fruits_detected"] == len(seen)
    assert last["detection_rate"] == len(seen) / len(truth)
    assert last["detection_rate_reference"] == len(seen) / env.world.num_sampled
    assert sum(info["new_fruit_voxels"] for info in infos) == len(seen)
    # Terminal reward: -T/T0 - (fruit voxels missed); the exploitation terms add up.
    assert last["reward_terminal"] == pytest.approx(-last["cov_trace"] / SMALL**3 / 4 - (len(truth) - len(seen)))
    assert sum(info["reward_exploitation"] for info in infos) == pytest.approx(len(seen) / 100)
    # The seen-set is per episode.
    _, info = env.reset(seed=101)
    assert info["fruits_detected"] == 0 and info["detection_rate"] == 0.0


def test_same_seed_same_episode():
    def run(env, seed):
        actions, rewards, infos = random_rollout(env, seed, policy_seed=9)
        return actions, rewards, np.array(env.trajectory), env.measurement_poses, env.world.grid

    a = run(Fruit3DEnv(lattice_size=SMALL, budget_range=(2.0, 3.0)), 5)
    env = Fruit3DEnv(lattice_size=SMALL, budget_range=(2.0, 3.0))
    b = run(env, 5)
    c = run(env, 5)  # the same env, reseeded
    for other in (b, c):
        assert a[0] == other[0] and a[1] == other[1]
        for x, y in zip(a[2:], other[2:]):
            np.testing.assert_array_equal(x, y)
    d = run(env, 6)
    assert not np.array_equal(a[4], d[4])


# ---------------------------------------------------------------- Gymnasium plumbing
def test_check_env_and_make():
    check_env(Fruit3DEnv(lattice_size=3, budget=2.0), skip_render_check=True)
    env = gym.make("offripp/Fruit3D-v0", lattice_size=3, budget=1.0)
    obs, info = env.reset(seed=0)
    assert obs["node_features"].shape == (80, 6) and obs["neighbors"].shape == (80, 80)
    assert obs["budget_feature"].shape == (80, 1) and obs["action_mask"].shape == (80,)
    assert info["cov_trace"] == 108.0 and info["budget"] == 1.0
    obs, *_ = env.step(int(np.flatnonzero(obs["action_mask"])[0]))
    env.close()


def test_render_rgb_array():
    env = Fruit3DEnv(lattice_size=3, budget=1.0, render_mode="rgb_array")
    random_rollout(env, seed=0, max_steps=3)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (480, 480, 3) and frame.std() > 0


def test_greedy_planner_runs_to_termination():
    env = Fruit3DEnv(lattice_size=SMALL, budget=3.0)
    planner = GreedyPlanner()
    obs, info = env.reset(seed=4)
    planner.reset(obs, env)
    for _ in range(300):
        action = planner.act(obs)
        row = obs["neighbors"][obs["current_node"]]
        allowed = np.flatnonzero(obs["action_mask"])
        assert action in allowed
        assert obs["node_features"][row[action], 5] == obs["node_features"][row[allowed], 5].max()
        obs, reward, terminated, truncated, info = env.step(action)
        assert not info["invalid_action"]
        if terminated or truncated:
            break
    assert terminated and info["remaining_budget"] < YAW_COST and info["detection_rate"] > 0


@pytest.mark.parametrize("kwargs, match", [
    ({"layout": "groves"}, "layout"),
    ({"budget": 0.0}, "budget"),
    ({"budget": 0.01}, "yaw_cost"),
    ({"budget_range": (3.0, 2.0)}, "budget_range"),
    ({"budget_range": (0.01, 2.0)}, "yaw_cost"),
    ({"lattice_size": 1}, "lattice_size"),
    ({"lattice_size": 4.0}, "lattice_size"),
    ({"lattice_dtype": "float16"}, "lattice_dtype"),
    ({"sample_length": 0.0}, "sample_length"),
    ({"max_steps": 0}, "max_steps"),
    ({"yaw_cost": -0.1}, "yaw_cost"),
    ({"length_scale": 0.0}, "length_scale"),
    ({"invalid_action": "ignore"}, "invalid_action"),
    ({"render_mode": "human"}, "render_mode"),
    ({"world": "orchard"}, "FruitWorld"),
    ({"blas_threads": 0}, "blas_threads"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Fruit3DEnv(**({"lattice_size": SMALL} | kwargs))


def test_bad_reset_options():
    env = Fruit3DEnv(lattice_size=SMALL)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"instance": None})
    with pytest.raises(ValueError, match="budget"):
        env.reset(seed=0, options={"budget": 0.0})
    with pytest.raises(RuntimeError, match="reset"):
        Fruit3DEnv(lattice_size=SMALL).step(1)
