"""Typed configs: JSON round trips, presets, and clear ConfigErrors for every bad input."""

from __future__ import annotations

import json

import pytest

from offripp.cli import main
from offripp.config import EVAL_PRESETS, ConfigError, LightConfig, EvalConfig, eval_preset


def custom_eval_config() -> EvalConfig:
    return EvalConfig(methods=["greedy", "raor:iterations=3"], budgets=[3.5, 4.0], episodes=3, seed=7,
                      env=LightConfig(num_nodes=40, k=12, budget_range=(2.0, 3.0), max_steps=64),
                      workers=1, pictures=False, gif=True)


# ---------------------------------------------------------------- round trips
def test_eval_config_round_trip(tmp_path):
    config = custom_eval_config()
    path = config.save(tmp_path / "sub" / "config.json")
    assert path.exists()
    assert json.loads(path.read_text())["kind"] == "EvalConfig"
    loaded = EvalConfig.load(path)
    assert loaded == config
    assert isinstance(loaded.env, LightConfig)
    assert isinstance(loaded.env.budget_range, tuple)
    assert EvalConfig.from_dict(config.to_dict()) == config


def test_env_config_round_trip(tmp_path):
    config = LightConfig(num_nodes=40, k=5, budget_range=(3.0, 4.5), sample_length=0.1, threshold=0.3)
    loaded = LightConfig.load(config.save(tmp_path / "env.json"))
    assert loaded == config
    assert loaded.budget_range == (3.0, 4.5)


def test_default_config_round_trip(tmp_path):
    assert EvalConfig.load(EvalConfig().save(tmp_path / "c.json")) == EvalConfig()


def test_integer_budgets_load_as_floats(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"budgets": [4, 6], "env": {"budget_range": [6, 8]}}))
    config = EvalConfig.load(path)
    assert config.budgets == [4.0, 6.0] and all(type(b) is float for b in config.budgets)
    assert config.env.budget_range == (6.0, 8.0)


# ---------------------------------------------------------------- presets
def test_presets_exist_and_differ():
    assert {"quick", "paper"} <= set(EVAL_PRESETS)
    quick, paper = eval_preset("quick"), eval_preset("paper")
    assert quick.episodes != paper.episodes
    assert quick.episodes < paper.episodes
    assert paper.episodes == 50


def test_preset_is_a_fresh_copy():
    config = eval_preset("quick")
    config.methods.append("something")
    config.env.num_nodes = 3
    assert eval_preset("quick") == EVAL_PRESETS["quick"]


def test_unknown_preset():
    with pytest.raises(ConfigError, match="unknown preset 'nope'.*quick"):
        eval_preset("nope")


# ---------------------------------------------------------------- errors
@pytest.mark.parametrize("data, message", [
    ({"bogus": 1}, r"unknown key\(s\) bogus"),
    ({"env": {"bogus": 1}}, r"LightConfig: unknown key\(s\) bogus"),
    ({"episodes": "five"}, r"EvalConfig\.episodes: expected int, got 'five'"),
    ({"episodes": 2.0}, r"EvalConfig\.episodes: expected int"),
    ({"seed": None}, r"EvalConfig\.seed: expected int"),
    ({"pictures": "yes"}, r"EvalConfig\.pictures: expected bool"),
    ({"methods": "greedy"}, r"EvalConfig\.methods: expected a list"),
    ({"methods": [1]}, r"EvalConfig\.methods: expected str"),
    ({"methods": []}, r"methods must name at least one method"),
    ({"budgets": ["x"]}, r"EvalConfig\.budgets: expected a number, got 'x'"),
    ({"budgets": [True]}, r"EvalConfig\.budgets: expected a number"),
    ({"budgets": [-1.0]}, r"budgets must be positive"),
    ({"budgets": [0]}, r"budgets must be positive"),
    ({"budgets": []}, r"budgets must be positive"),
    ({"episodes": 0}, r"episodes must be >= 1"),
    ({"workers": -1}, r"workers must be >= 0"),
    ({"env": {"num_nodes": 40, "k": 43}}, r"LightConfig\.k must be in \[2, num_nodes \+ 2\], got 43"),
    ({"env": {"k": 1}}, r"LightConfig\.k must be in"),
    ({"env": {"num_nodes": 0}}, r"LightConfig\.num_nodes must be >= 1"),
    ({"env": {"budget_range": [8.0, 6.0]}}, r"budget_range"),
    ({"env": {"budget_range": [-1.0, 6.0]}}, r"budget_range"),
    ({"env": {"budget_range": 6.0}}, r"LightConfig\.budget_range: expected a list"),
    ({"env": {"length_scale": "wide"}}, r"LightConfig\.length_scale: expected a number"),
    ({"env": []}, r"LightConfig: expected a JSON object"),
    ({"kind": "LightConfig"}, r"expected an? EvalConfig config.*LightConfig"),
])
def test_bad_eval_config_values(data, message):
    with pytest.raises(ConfigError, match=message):
        EvalConfig.from_dict(data)


def test_k_up_to_num_nodes_plus_two_is_fine():
    assert LightConfig.from_dict({"num_nodes": 40, "k": 42}).k == 42


@pytest.mark.parametrize("data", [[1, 2], "config", None, 3])
def test_config_must_be_an_object(data):
    with pytest.raises(ConfigError, match="expected a JSON object"):
        EvalConfig.from_dict(data)
    with pytest.raises(ConfigError, match="expected a JSON object"):
        LightConfig.from_dict(data)


def test_replace_validates():
    with pytest.raises(ConfigError, match="episodes"):
        EvalConfig().replace(episodes=-3)
    with pytest.raises(ConfigError, match="k must be"):
        LightConfig().replace(num_nodes=40, k=100)


def test_missing_file(tmp_path):
    path = tmp_path / "nope.json"
    with pytest.raises(ConfigError, match="config file not found") as err:
        EvalConfig.load(path)
    assert "nope.json" in str(err.value)


def test_malformed_json_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="bad.json: not valid JSON"):
        EvalConfig.load(path)


def test_load_error_names_the_file(tmp_path):
    path = tmp_path / "typo.json"
    path.write_text(json.dumps({"episodes": "five"}))
    with pytest.raises(ConfigError, match=r"typo\.json: EvalConfig\.episodes: expected int"):
        EvalConfig.load(path)


# ---------------------------------------------------------------- CLI
def _assert_cli_error(capsys, argv, fragment):
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2
    assert err.startswith("offripp: error:"), err
    assert fragment in err
    assert "Traceback" not in err and "Traceback" not in out
    return err


@pytest.mark.parametrize("content, fragment", [
    ("{not json", "not valid JSON"),
    (json.dumps({"episodes": "five"}), "EvalConfig.episodes: expected int, got 'five'"),
    (json.dumps({"bogus": 1}), "unknown key(s) bogus"),
    (json.dumps({"budgets": [-4.0]}), "budgets must be positive"),
    (json.dumps({"env": {"num_nodes": 40, "k": 100}}), "LightConfig.k must be in"),
    (json.dumps([1, 2]), "expected a JSON object"),
])
def test_cli_bad_config_file(tmp_path, capsys, content, fragment):
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    out_dir = tmp_path / "out"
    _assert_cli_error(capsys, ["evaluate", "--config", str(bad), "--out", str(out_dir), "--quiet"], fragment)
    assert not out_dir.exists()


def test_cli_missing_config_file(tmp_path, capsys):
    _assert_cli_error(capsys, ["evaluate", "--config", str(tmp_path / "missing.json"),
                               "--out", str(tmp_path / "out"), "--quiet"], "config file not found")


def test_cli_bad_overrides(tmp_path, capsys):
    base = ["evaluate", "--methods", "greedy", "--out", str(tmp_path / "out"), "--quiet"]
    _assert_cli_error(capsys, base + ["--nodes", "40", "--k", "100"], "k must be in")
    _assert_cli_error(capsys, base + ["--budgets", "-1"], "budgets must be positive")
    _assert_cli_error(capsys, base + ["--episodes", "0"], "episodes must be >= 1")
    assert not (tmp_path / "out").exists()


def test_cli_debug_shows_the_traceback_instead_of_the_message(tmp_path, capsys):
    """A user error is one line and exit code 2; with --debug the exception propagates, so a
    real bug behind a RuntimeError or OSError can be traced."""
    from offripp.cli import main

    missing = str(tmp_path / "missing.json")
    assert main(["evaluate", "--config", missing]) == 2
    assert capsys.readouterr().err.strip() == f"offripp: error: config file not found: {missing}"
    with pytest.raises(ConfigError, match="config file not found"):
        main(["--debug", "evaluate", "--config", missing])
