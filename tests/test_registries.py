"""The per-layer task tables, the algorithm table and the renamed config names agree."""

from __future__ import annotations

import json

import pytest

from offripp.algos import ALGORITHMS, offline_config
from offripp.cli import OFFLINE_ALGORITHM_NAMES
from offripp.config import (TASKS, CollectConfig, ConfigError, EnvConfig, EvalConfig, Fruit3DConfig, LightConfig,
                            task_config, task_of_env_config)
from offripp.data.codecs import CODECS
from offripp.envs import ENVS, Fruit3DEnv, LightIntensityEnv, make_env
from offripp.nets import TASK_NETWORKS
from offripp.nets.offripp import OFFRIPP_NETWORKS


def test_every_task_table_covers_the_same_tasks():
    from offripp.algos.ppo import _TASK_TRAINING
    from offripp.cli import _TASK_ENV_FLAGS
    from offripp.data.minari_export import _MINARI_TASKS
    from offripp.eval.anchors import _PAPER_CELL_BY_TASK, _PUBLISHED_BY_TASK

    assert set(ENVS) == set(CODECS) == set(TASK_NETWORKS) == set(OFFRIPP_NETWORKS) == set(TASKS)
    assert set(_TASK_TRAINING) == set(_TASK_ENV_FLAGS) == set(_PAPER_CELL_BY_TASK) == set(_PUBLISHED_BY_TASK) \
        == set(_MINARI_TASKS) == set(TASKS)
    for name, spec in TASKS.items():
        assert spec.name == name and CODECS[name].config_class is spec.config_class
        assert TASK_NETWORKS[name].task == name and OFFRIPP_NETWORKS[name].task == name


def test_task_config_picks_the_section_of_each_task():
    config = EvalConfig(task="fruit3d")
    assert task_config(config) is config.fruit3d and task_config(config, "light") is config.env
    assert task_of_env_config(config.env) == "light" and task_of_env_config(config.fruit3d) == "fruit3d"
    with pytest.raises(ConfigError, match="unknown task"):
        task_config(config, "moon")


def test_make_env_builds_the_task_env_with_the_config_and_options():
    env = make_env(LightConfig(num_nodes=30, k=6), invalid_action="raise")
    assert isinstance(env, LightIntensityEnv)
    env.reset(seed=1)
    assert env.graph.num_nodes == 32 and env.k == 6  # the nodes plus start and destination
    fruit = make_env(Fruit3DConfig(lattice_size=6))
    assert isinstance(fruit, Fruit3DEnv) and fruit.lattice_size == 6


def test_the_command_line_knows_every_registered_algorithm():
    assert tuple(ALGORITHMS) == OFFLINE_ALGORITHM_NAMES
    for name, spec in ALGORITHMS.items():
        assert isinstance(offline_config(name), spec.config_class)
        assert spec.planner("RUN").split(":")[0] in ("offripp", "bc", "catnipp")
    assert ALGORITHMS["ppo-offline"].row("fruit3d") == "3D RL-based IPP (Offline Trained)"
    assert ALGORITHMS["ppo-offline"].row("light") == "CAtNIPP (Offline Trained)"
    # Only offline PPO's config uses "epochs" for something else than passes over the data.
    assert [name for name, spec in ALGORITHMS.items() if spec.passes_outside_config] == ["ppo-offline"]
    assert [name for name, spec in ALGORITHMS.items() if spec.learns_q] == ["offripp"]


def test_the_table_gives_the_passes_only_to_the_algorithm_that_takes_them_separately():
    from offripp.eval.reproduce import ReproduceConfig, _passes

    config = ReproduceConfig(ppo_offline_passes=0.25)
    assert _passes("ppo-offline", config) == 0.25
    assert _passes("offripp", config) is None and _passes("bc", config) is None


def test_every_task_has_a_default_online_ppo_preset_of_that_task():
    from offripp.algos.ppo import DEFAULT_PPO_PRESETS, ppo_preset

    assert set(DEFAULT_PPO_PRESETS) == set(TASKS)
    for task, preset in DEFAULT_PPO_PRESETS.items():
        assert ppo_preset(preset).task == task


def test_configs_saved_under_the_former_names_still_load(tmp_path):
    from offripp.algos.offripp import OffRIPPConfig

    assert EnvConfig is LightConfig
    old = tmp_path / "env.json"
    old.write_text(json.dumps({"kind": "EnvConfig", "num_nodes": 120, "field_order": "blocked"}))
    assert LightConfig.load(old) == LightConfig(num_nodes=120, field_order="blocked")
    # An OffRIPP config written before the threshold was renamed (key "tau").
    saved = tmp_path / "offripp.json"
    saved.write_text(json.dumps({"kind": "OffRIPPConfig", "tau": 0.05, "threshold_rule": "absolute"}))
    assert OffRIPPConfig.load(saved).threshold == 0.05
    saved.write_text(json.dumps({"kind": "OffRIPPConfig", "tau": 0.05, "threshold": 0.1}))
    with pytest.raises(ConfigError, match="not both"):
        OffRIPPConfig.load(saved)
    # A collection config nests the light config without a kind: unaffected by the rename.
    assert CollectConfig.from_dict(CollectConfig().to_dict()) == CollectConfig()
