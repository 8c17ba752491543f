import json

import numpy as np
import pytest

from offripp.envs.light import Instance, InstanceError, evaluation_seed


@pytest.fixture
def instance():
    return Instance.sample(3, num_nodes=30, budget=7.5)


def write(tmp_path, payload, name="inst.json"):
    path = tmp_path / name
    path.write_text(payload if isinstance(payload, str) else json.dumps(payload))
    return path


def test_instance_error_is_value_error():
    assert issubclass(InstanceError, ValueError)


def test_json_round_trip(tmp_path, instance):
    path = tmp_path / "inst.json"
    instance.to_json(path)
    back = Instance.from_json(path)
    np.testing.assert_array_equal(back.node_coords, instance.node_coords)
    np.testing.assert_array_equal(back.field_means, instance.field_means)
    np.testing.assert_array_equal(back.field_sigmas, instance.field_sigmas)
    assert back.budget == instance.budget == 7.5
    assert back.num_nodes == 32
    assert back.field_order == instance.field_order == "interleaved"
    # and the file is plain JSON with the documented keys, the draw order (version) included
    assert set(json.loads(path.read_text())) == {"node_coords", "field_means", "field_sigmas", "budget", "field_order"}
    assert json.loads(path.read_text())["field_order"] == "interleaved"


def test_dict_round_trip(instance):
    back = Instance.from_dict(json.loads(json.dumps(instance.to_dict())))
    np.testing.assert_array_equal(back.node_coords, instance.node_coords)
    assert back.budget == instance.budget


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("budget"), "budget"),
        (lambda d: d.pop("field_sigmas"), "field_sigmas"),
        (lambda d: d.update(node_coords=[[0.1, 0.2, 0.3]] * 5), "node_coords"),
        (lambda d: d.update(node_coords=[[0.1, 0.2], [0.3]]), "node_coords"),
        (lambda d: d.update(node_coords=[[0.1, 0.2]]), "node_coords"),
        (lambda d: d.update(node_coords="nodes"), "node_coords"),
        (lambda d: d.update(field_means=[[0.5, 0.5]]), "same length"),
        (lambda d: d.update(field_sigmas=[[0.01, -0.01]] * len(d["field_means"])), "positive"),
        (lambda d: d.update(field_sigmas=[[0.01, 0.0]] * len(d["field_means"])), "positive"),
        (lambda d: d.update(field_means=[["a", "b"]] * len(d["field_sigmas"])), "field_means"),
        (lambda d: d.update(node_coords=[[str(v) for v in row] for row in d["node_coords"]]), "node_coords"),
        (lambda d: d.update(node_coords=[[True, False]] * 4), "node_coords"),
        (lambda d: d.update(budget="eight"), "budget"),
        (lambda d: d.update(budget="8.0"), "budget"),
        (lambda d: d.update(budget=True), "budget"),
        (lambda d: d.update(budget=None), "budget"),
        (lambda d: d.update(budget=[8.0]), "budget"),
        (lambda d: d.update(budget=-1.0), "budget"),
        (lambda d: d.update(budget=0), "budget"),
    ],
)
def test_malformed_files_raise_instance_error(tmp_path, instance, mutate, message):
    data = instance.to_dict()
    mutate(data)
    path = write(tmp_path, data)
    with pytest.raises(InstanceError, match=message) as err:
        Instance.from_json(path)
    assert str(path) in str(err.value)


def test_non_finite_values_raise(tmp_path, instance):
    data = instance.to_dict()
    text = json.dumps(data).replace('"budget": 7.5', '"budget": NaN')
    assert "NaN" in text
    with pytest.raises(InstanceError, match="budget"):
        Instance.from_json(write(tmp_path, text))
    data["node_coords"][3][0] = float("inf")
    with pytest.raises(InstanceError, match="finite"):
        Instance.from_json(write(tmp_path, json.dumps(data)))


@pytest.mark.parametrize("payload", ["{not json", "", "[1, 2", '{"budget": 1,}'])
def test_bad_json_raises(tmp_path, payload):
    with pytest.raises(InstanceError, match="not valid JSON"):
        Instance.from_json(write(tmp_path, payload))


def test_binary_garbage_raises(tmp_path):
    path = tmp_path / "garbage.json"
    path.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(InstanceError):
        Instance.from_json(path)


def test_not_an_object_raises(tmp_path):
    with pytest.raises(InstanceError, match="object"):
        Instance.from_json(write(tmp_path, [1, 2, 3]))


def test_missing_file_raises(tmp_path):
    with pytest.raises(InstanceError, match="not found"):
        Instance.from_json(tmp_path / "nope.json")


def test_sample_is_deterministic():
    a = Instance.sample(17, num_nodes=40)
    b = Instance.sample(17, num_nodes=40)
    np.testing.assert_array_equal(a.node_coords, b.node_coords)
    np.testing.assert_array_equal(a.field_means, b.field_means)
    np.testing.assert_array_equal(a.field_sigmas, b.field_sigmas)
    assert a.budget == b.budget
    assert 6.0 <= a.budget <= 8.0
    assert a.node_coords.shape == (42, 2)
    c = Instance.sample(18, num_nodes=40)
    assert not np.array_equal(a.node_coords, c.node_coords)


@pytest.mark.parametrize("order", ["interleaved", "blocked"])
def test_sample_call_order_matches_reference(order):
    """Each part of an instance comes from its own fresh stream of the seed: budget; then
    destination, start and points; then the field, drawn in ``order``. Checked against draws
    written out here: interleaved = count, then per Gaussian mean (2) and variances (2), the
    reference's order; blocked = count, all means, all variances (offripp's earlier order)."""
    seed = 5
    inst = Instance.sample(seed, num_nodes=20, field_order=order)
    assert inst.field_order == order
    assert inst.budget == np.random.RandomState(seed).uniform(6.0, 8.0)
    rng = np.random.RandomState(seed)
    np.testing.assert_array_equal(inst.node_coords[0], rng.rand(2))
    np.testing.assert_array_equal(inst.node_coords[1], rng.rand(2))
    np.testing.assert_array_equal(inst.node_coords[2:], rng.rand(20, 2))
    rng = np.random.RandomState(seed)
    count = rng.randint(8, 13)
    if order == "blocked":
        means, variances = rng.rand(count, 2), rng.uniform(5e-5, 2e-4, size=(count, 2))
    else:
        draws = [(rng.rand(2), rng.uniform(5e-5, 2e-4, size=2)) for _ in range(count)]
        means, variances = np.array([d[0] for d in draws]), np.array([d[1] for d in draws])
    np.testing.assert_array_equal(inst.field_means, means)
    np.testing.assert_array_equal(inst.field_sigmas, np.sqrt(variances))


def test_sample_default_is_the_reference_order_and_the_roadmap_does_not_depend_on_it():
    """The default order is the reference's; the two orders share roadmap, budget and count
    (only the per-Gaussian parameters move), and the first Gaussian's mean is the same."""
    new = Instance.sample(101, num_nodes=50, budget=8.0, start=(0, 0), destination=(1, 1))
    old = Instance.sample(101, num_nodes=50, budget=8.0, start=(0, 0), destination=(1, 1), field_order="blocked")
    assert new.field_order == "interleaved" and old.field_order == "blocked"
    np.testing.assert_array_equal(new.node_coords, old.node_coords)
    assert new.budget == old.budget
    assert len(new.field_means) == len(old.field_means)
    np.testing.assert_array_equal(new.field_means[0], old.field_means[0])
    assert not np.array_equal(new.field_means, old.field_means)


def test_reference_seed_101_mixture():
    """The reference's own test instance 1 (seed 101) has 11 Gaussians with these first
    three means (read off the public reference environment); the blocked order
    drew (0.1715, 0.6853) as the second mean instead."""
    inst = Instance.sample(101, num_nodes=400, budget=8.0, start=(0, 0), destination=(1, 1))
    assert len(inst.field_means) == 11
    np.testing.assert_allclose(inst.field_means[:3], [[0.5707, 0.0285], [0.8339, 0.3070], [0.1899, 0.5542]],
                               atol=5e-5)
    old = Instance.sample(101, num_nodes=400, budget=8.0, start=(0, 0), destination=(1, 1), field_order="blocked")
    np.testing.assert_allclose(old.field_means[:3], [[0.5707, 0.0285], [0.1715, 0.6853], [0.8339, 0.3070]],
                               atol=5e-5)


def test_file_without_field_order_is_blocked(tmp_path, instance):
    """An instance file written before the version existed has no ``field_order``: it was
    drawn in the blocked order, and says so when read back; an unknown order is refused."""
    data = instance.to_dict()
    del data["field_order"]
    assert Instance.from_json(write(tmp_path, data)).field_order == "blocked"
    data["field_order"] = "shuffled"
    with pytest.raises(InstanceError, match="field_order"):
        Instance.from_json(write(tmp_path, data))
    with pytest.raises(InstanceError, match="field order"):
        Instance.sample(1, num_nodes=10, field_order="shuffled")


@pytest.mark.parametrize("order", ["interleaved", "blocked"])
def test_held_out_instances_stay_disjoint_from_the_protocol(order):
    """The held-out instances (base seed 50, the tau sweep's and snapshot selection's) never
    share a seed, a roadmap or a field with the 50 protocol instances (base seed 0), in
    either order: their seeds are 51 mod 100 against 1 mod 100."""
    protocol = {evaluation_seed(0, i) for i in range(50)}
    held_out = {evaluation_seed(50, i) for i in range(50)}
    assert not protocol & held_out
    assert {s % 100 for s in protocol} == {1} and {s % 100 for s in held_out} == {51}
    fields, roadmaps = set(), set()
    for seed in sorted(protocol | held_out):
        inst = Instance.sample(seed, num_nodes=5, budget=8.0, start=(0, 0), destination=(1, 1), field_order=order)
        fields.add(tuple(inst.field_means.ravel()))
        roadmaps.add(tuple(inst.node_coords[2:].ravel()))
    assert len(fields) == len(roadmaps) == 100  # 100 different fields and roadmaps


def test_sample_fixed_endpoints_and_budget():
    inst = Instance.sample(4, num_nodes=25, budget=9.0, start=(0.0, 0.0), destination=(1.0, 1.0))
    np.testing.assert_array_equal(inst.node_coords[0], [1.0, 1.0])
    np.testing.assert_array_equal(inst.node_coords[1], [0.0, 0.0])
    assert inst.budget == 9.0
    again = Instance.sample(4, num_nodes=25, budget=9.0, start=(0.0, 0.0), destination=(1.0, 1.0))
    np.testing.assert_array_equal(inst.node_coords, again.node_coords)
    assert np.all((inst.node_coords[2:] >= 0) & (inst.node_coords[2:] < 1))


def test_sample_rejects_bad_arguments():
    with pytest.raises(InstanceError):
        Instance.sample(0, num_nodes=0)


def test_direct_construction_validates():
    with pytest.raises(InstanceError, match="budget"):
        Instance([[0, 0], [1, 1]], [[0.5, 0.5]], [[0.01, 0.01]], -2.0)
    with pytest.raises(InstanceError, match="at least"):
        Instance([[0, 0]], [[0.5, 0.5]], [[0.01, 0.01]], 2.0)
    ok = Instance([[0, 0], [1, 1]], [[0.5, 0.5]], [[0.01, 0.01]], 2)
    assert ok.budget == 2.0 and isinstance(ok.budget, float)


def test_evaluation_seed():
    for i in range(5):
        assert evaluation_seed(0, i) == 1 + 100 * (i + 1)
    assert evaluation_seed(0, 0) == 101
    assert evaluation_seed(1000, 2) == 1000 + 301
