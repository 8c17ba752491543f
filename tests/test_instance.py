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
    # and the file is plain JSON with the documented keys
    assert set(json.loads(path.read_text())) == {"node_coords", "field_means", "field_sigmas", "budget"}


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


def test_sample_call_order_matches_reference():
    # seed -> budget; seed -> destination, start, points; seed -> field (8-12 blobs).
    seed = 5
    inst = Instance.sample(seed, num_nodes=20)
    assert inst.budget == np.random.RandomState(seed).uniform(6.0, 8.0)
    rng = np.random.RandomState(seed)
    np.testing.assert_array_equal(inst.node_coords[0], rng.rand(2))
    np.testing.assert_array_equal(inst.node_coords[1], rng.rand(2))
    np.testing.assert_array_equal(inst.node_coords[2:], rng.rand(20, 2))
    rng = np.random.RandomState(seed)
    count = rng.randint(8, 13)
    np.testing.assert_array_equal(inst.field_means, rng.rand(count, 2))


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
