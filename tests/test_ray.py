"""Ray execution gives the same results as local processes (skipped when Ray is not installed,
a failure in CI, whose dev extra installs it)."""

import dataclasses
import filecmp

import pytest

from _helpers import require_module  # tests/ is on sys.path under pytest

ray = require_module("ray")

from offripp.config import CollectConfig, LightConfig, EvalConfig  # noqa: E402
from offripp.collect import collect  # noqa: E402
from offripp.eval.runner import evaluate  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def ray_cluster():
    ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True)
    yield
    ray.shutdown()


def _without_timings(row):
    return {k: v for k, v in dataclasses.asdict(row).items() if k not in ("planning_time_s", "env_time_s")}


def test_evaluate_on_ray_equals_local():
    config = EvalConfig(methods=["greedy", "raor:iterations=1"], budgets=[3.0], episodes=2,
                        env=LightConfig(num_nodes=30), workers=1, pictures=False)
    local = evaluate(config, progress=False)
    remote = evaluate(config, ray_address="local", progress=False)
    assert [_without_timings(r) for r in local] == [_without_timings(r) for r in remote]


def test_collect_on_ray_writes_identical_shards(tmp_path):
    config = CollectConfig(behaviour="greedy", episodes=6, episodes_per_shard=3,
                           env=LightConfig(num_nodes=30, budget_range=(2.0, 2.5)), workers=1)
    collect(config, tmp_path / "local", progress=False)
    collect(config, tmp_path / "ray", ray_address="local", progress=False)
    for shard in ("shard-00000.npz", "shard-00001.npz"):
        assert filecmp.cmp(tmp_path / "local" / shard, tmp_path / "ray" / shard, shallow=False)


def test_ppo_rollouts_on_ray_equal_local():
    import torch

    from offripp.algos.ppo import ppo_preset, rollout_round
    from offripp.nets import CatnippNet
    from offripp.parallel import TaskPool

    config = ppo_preset("quick").replace(episodes_per_round=4, nodes_range=(30, 40), snapshot_every=4)
    torch.manual_seed(0)
    net = CatnippNet()
    local = rollout_round(net, config, 0)
    with TaskPool(workers=2, ray_address="local") as pool:
        remote = rollout_round(net, config, 0, pool)
    assert [e.action.tolist() for e in remote] == [e.action.tolist() for e in local]
