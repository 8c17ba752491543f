"""Method specs: registered names, options, user classes via module:Class, and rejections."""

from __future__ import annotations

import importlib.util
import textwrap

import pytest

from offripp.config import LightConfig, EvalConfig
from offripp.eval.runner import evaluate
from offripp.planners import (
    GreedyPlanner,
    UnknownMethodError,
    parse_method_options,
    available_planners,
    make_planner,
    register_planner,
    validate_method,
)
from offripp.planners import _REGISTRY

HAS_RAOR = importlib.util.find_spec("offripp.planners.raor") is not None

USER_MODULE = textwrap.dedent('''
    import numpy as np


    class UserPlanner:
        """First feasible slot; deliberately no ``name`` attribute (optional for planners)."""

        def __init__(self, seed=None):
            self.seed = seed
            self.resets = 0

        def reset(self, obs, env=None):
            self.resets += 1

        def act(self, obs):
            return int(np.flatnonzero(np.asarray(obs["action_mask"]))[0])


    class NamedPlanner(UserPlanner):
        name = "named"


    class NotAPlanner:
        def act(self, obs):
            return 1


    NOT_CALLABLE = 3
''')


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """A planner module (and a package) importable from a temporary sys.path entry."""
    (tmp_path / "offripp_user_planners.py").write_text(USER_MODULE)
    package = tmp_path / "offripp_user_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "mine.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "offripp_user_planners"


def test_greedy():
    planner = make_planner("greedy")
    assert isinstance(planner, GreedyPlanner)
    assert planner.name == "greedy"
    assert "greedy" in available_planners()
    validate_method("greedy")


@pytest.mark.skipif(not HAS_RAOR, reason="offripp.planners.raor is not available")
def test_raor_registered_with_options_and_seed():
    from offripp.planners.raor import RAOrPlanner

    assert "raor" in available_planners()
    planner = make_planner("raor")
    assert isinstance(planner, RAOrPlanner) and planner.name == "raor"
    planner = make_planner("raor:iterations=3,horizon=2.5", seed=7)
    assert planner.iterations == 3 and type(planner.iterations) is int
    assert planner.horizon == 2.5 and type(planner.horizon) is float
    assert planner.seed == 7


@pytest.mark.skipif(not HAS_RAOR, reason="offripp.planners.raor is not available")
def test_raor_bad_option_name():
    with pytest.raises(UnknownMethodError, match="bad options for method 'raor:nonsense=1'"):
        make_planner("raor:nonsense=1")


def test_parse_options_types():
    options = parse_method_options("key=1,other=2.5")
    assert options == {"key": 1, "other": 2.5}
    assert type(options["key"]) is int and type(options["other"]) is float
    assert parse_method_options("a=true,b=false,c=text,d=-3,e=1e-3") == {
        "a": True, "b": False, "c": "text", "d": -3, "e": 1e-3}
    assert parse_method_options("") == {}
    with pytest.raises(ValueError, match="expected key=value"):
        parse_method_options("a=1,b")


def test_options_reach_a_registered_factory():
    seen = {}

    def factory(key=0, other=0.0):
        seen.update(key=key, other=other)
        return GreedyPlanner()

    register_planner("offripp-test-options", factory)
    try:
        planner = make_planner("offripp-test-options:key=1,other=2.5", seed=3)  # no seed param: dropped
        assert isinstance(planner, GreedyPlanner)
        assert seen == {"key": 1, "other": 2.5}
        assert type(seen["key"]) is int and type(seen["other"]) is float
    finally:
        _REGISTRY.pop("offripp-test-options", None)


def test_greedy_rejects_options():
    with pytest.raises(UnknownMethodError, match="bad options"):
        make_planner("greedy:depth=3")


@pytest.mark.parametrize("spec", ["nope", "Greedy", "nope:x=1", "nothing_here"])
def test_unknown_name_lists_known_names(spec):
    with pytest.raises(UnknownMethodError) as err:
        make_planner(spec)
    message = str(err.value)
    assert f"unknown method {spec!r}" in message
    for name in available_planners():
        assert name in message
    assert "module:Class" in message


def test_unknown_method_is_a_value_error():
    assert issubclass(UnknownMethodError, ValueError)


def test_user_class_from_module(user_module):
    spec = f"{user_module}:UserPlanner"
    planner = make_planner(spec, seed=11)
    assert type(planner).__name__ == "UserPlanner"
    assert planner.name == spec  # defaulted to the spec
    assert planner.seed == 11
    named = make_planner(f"{user_module}:NamedPlanner")
    assert named.name == "named"
    dotted = make_planner("offripp_user_pkg.mine:UserPlanner")
    assert type(dotted).__name__ == "UserPlanner"


def test_user_class_evaluated_by_the_runner(user_module):
    spec = f"{user_module}:UserPlanner"
    config = EvalConfig(methods=[spec, "greedy"], budgets=[3.0], episodes=2, env=LightConfig(num_nodes=40),
                        workers=1, pictures=False)
    rows = evaluate(config, out_dir=None, progress=False)
    assert [(r.method, r.episode) for r in rows] == [(spec, 0), (spec, 1), ("greedy", 0), ("greedy", 1)]
    for row in rows:
        assert row.success and row.steps >= 1 and row.remaining_budget >= 0
        assert row.cov_trace <= 900.0


def test_class_without_the_protocol_is_rejected(user_module):
    with pytest.raises(UnknownMethodError, match="does not implement Planner"):
        make_planner(f"{user_module}:NotAPlanner")


def test_bad_user_specs(user_module):
    with pytest.raises(UnknownMethodError, match="cannot import planner class"):
        make_planner(f"{user_module}:Missing")
    with pytest.raises(UnknownMethodError, match="cannot import planner class"):
        make_planner("offripp_no_such_module.sub:Planner")
    with pytest.raises(UnknownMethodError):
        make_planner(f"{user_module}:NOT_CALLABLE")


def test_validate_method_rejects_early(user_module):
    validate_method(f"{user_module}:UserPlanner")
    with pytest.raises(UnknownMethodError):
        validate_method(f"{user_module}:NotAPlanner")
    with pytest.raises(UnknownMethodError):
        validate_method("nope")


def test_random_planner_plays_feasible_reproducible_episodes():
    """Only unmasked slots, the budget never negative, the same moves for the same seed
    (reseeded at every reset), other moves for another seed."""
    import numpy as np

    from offripp.envs.light.env import LightIntensityEnv

    def play(seed: int) -> list[int]:
        env = LightIntensityEnv(num_nodes=40, budget_range=(3.0, 3.0))
        planner = make_planner("random", seed=seed)
        obs, _ = env.reset(seed=5)
        planner.reset(obs, env)
        moves, done = [], False
        while not done:
            slot = planner.act(obs)
            assert obs["action_mask"][slot] > 0
            moves.append(slot)
            obs, _, terminated, truncated, _ = env.step(slot)
            assert env.remaining_budget >= 0
            done = terminated or truncated
        planner.reset(obs, env)  # a second episode with the same planner starts alike
        return moves

    first = play(1)
    assert play(1) == first
    assert play(2) != first
    assert len(set(first)) > 1 and np.all(np.asarray(first) >= 0)
