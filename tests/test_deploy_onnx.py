"""ONNX export and the torch-free onnxruntime planner: same decisions as PyTorch over
whole episodes, the BCQ rule in numpy equal to torch's, and no torch import."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from _helpers import require_module
from offripp.algos.offripp import OffRIPPConfig
from offripp.nets.offripp import OffRIPPNet, allowed_slots
from offripp.cli import main
from offripp.deploy.export import check_export, export_onnx
from offripp.deploy.onnx_runtime import OnnxPlanner, bcq_allowed
from offripp.nets.checkpoint import CheckpointError, save_checkpoint

require_module("onnxruntime")
require_module("onnx")

ROOT = Path(__file__).resolve().parents[1]
EXPERT = ROOT / "models/light/catnipp-expert.pt"
# Float32 accuracy across kernels (AVX2 vs AVX-512, fused vs unfused attention, an LSTM
# state carried over ~70 decisions): measured 2e-5 relative on an AVX2 core.
RELATIVE = 3e-4


@pytest.fixture(scope="module")
def expert_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_onnx(EXPERT, tmp_path_factory.mktemp("onnx") / "expert.onnx")


def offripp_run(folder: Path, tau: float = 0.3, rule: str = "relative") -> Path:
    """An OffRIPP run folder with seeded random weights (a finished training's layout)."""
    torch.manual_seed(5)
    net = OffRIPPNet()
    with torch.no_grad():
        for parameter in net.q.parameters():
            parameter.mul_(5.0)  # spread Q so that the rule, not a tie, picks the slot
    config = OffRIPPConfig(threshold=tau, threshold_rule=rule)
    save_checkpoint({"architecture": net.architecture, "model": net.state_dict(), "algo": "offripp",
                     "config": config.to_dict(), "steps": 1, "transitions": 1, "wall_s": 0.0, "dataset": {},
                     "complete": True}, folder / "model.pt")
    return folder


def test_exported_expert_decides_as_pytorch_over_whole_episodes(expert_onnx: Path) -> None:
    stats = check_export(EXPERT, expert_onnx, episodes=2, budget=8.0)
    assert stats["decisions"] > 100
    assert stats["different_actions"] == 0
    assert stats["max_rel_log_prob"] < RELATIVE
    assert stats["max_rel_second"] < RELATIVE


@pytest.mark.parametrize("rule, tau", [("relative", 0.3), ("absolute", 0.05)])
def test_exported_offripp_run_has_q_and_behaviour_heads_and_the_same_decisions(tmp_path: Path, rule: str,
                                                                               tau: float) -> None:
    run = offripp_run(tmp_path / "run", tau=tau, rule=rule)
    model = export_onnx(run, tmp_path / "offripp.onnx")
    planner = OnnxPlanner(model)
    assert planner.kind == "offripp" and planner.rule == rule and planner.threshold == tau
    assert [o.name for o in planner.session.get_outputs()] == ["log_probs", "q", "hidden_out", "cell_out"]
    stats = check_export(run, model, episodes=1, budget=6.0, num_nodes=120)
    assert stats["decisions"] > 5 and stats["different_actions"] == 0
    assert stats["max_rel_log_prob"] < RELATIVE and stats["max_rel_second"] < RELATIVE


def test_numpy_bcq_rule_equals_torch_rule() -> None:
    rng = np.random.default_rng(0)
    for rule in ("relative", "absolute"):
        for tau in (0.0, 0.1, 0.3, 0.9, 1.0):
            logits = rng.normal(0, 3, (64, 20)).astype(np.float32)
            log_beta = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
            mask = rng.random((64, 20)) > 0.4
            mask[:, 5] = True
            expected = allowed_slots(torch.as_tensor(log_beta), torch.as_tensor(mask), tau, rule).numpy()
            assert np.array_equal(bcq_allowed(log_beta, mask, tau, rule), expected), (rule, tau)


def test_bc_run_folder_exports_as_a_policy(tmp_path: Path, expert_onnx: Path) -> None:
    run = tmp_path / "bc-run"
    run.mkdir()
    (run / "model.pt").write_bytes(EXPERT.read_bytes())
    planner = OnnxPlanner(export_onnx(run, tmp_path / "bc.onnx"))
    assert planner.kind == "policy"
    assert planner.metadata["source_sha256"] == OnnxPlanner(expert_onnx).metadata["source_sha256"]


def test_fruit3d_network_is_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="fruit3d"):
        export_onnx(ROOT / "models/fruit3d/ppo-ep001440.pt", tmp_path / "x.onnx")


def test_cli_export(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "model.onnx"
    assert main(["export", str(EXPERT), "--format", "onnx", "--out", str(out)]) == 0
    assert out.is_file() and "wrote" in capsys.readouterr().out


# Runs with torch unimportable: a meta-path finder refuses it (as on a Raspberry Pi without torch).
TORCH_FREE = textwrap.dedent("""
    import sys

    class NoTorch:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError("torch is blocked in this test")

    sys.meta_path.insert(0, NoTorch())
    try:
        import torch
    except ImportError:
        pass
    else:
        raise SystemExit("the blocker does not work")
    from offripp.deploy import OnlinePlanner
    online = OnlinePlanner.from_spec(sys.argv[1])
    decision = online.start(arena=(0, 0, 1.5, 1.5), start=(0, 0), destination=(1.5, 1.5), budget=12, num_nodes=100)
    for _ in range(3):
        online.observe(decision.waypoint, 0.5)
        decision = online.next_waypoint(decision.waypoint)
    assert not any(name == "torch" or name.startswith("torch.") for name in sys.modules)
    print("ok", decision.node, round(decision.cov_trace, 6))
""")


def test_onnx_planner_runs_with_torch_unimportable(expert_onnx: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # the next-move runtime, and the shipped waypoint student's export on the waypoint planner
    for spec in (f"onnx:{expert_onnx}", "waypoint:models/bc/light-raor-waypoints/model.onnx"):
        done = subprocess.run([sys.executable, "-c", TORCH_FREE, spec], capture_output=True, text=True,
                              env=env, cwd=ROOT, timeout=120)
        assert done.returncode == 0, (spec, done.stderr)
        assert done.stdout.startswith("ok")


def test_onnx_planner_in_online_planner_matches_pytorch_planner(expert_onnx: Path) -> None:
    from offripp.deploy import OnlinePlanner

    routes = []
    for spec in (f"catnipp:{EXPERT}", f"onnx:{expert_onnx}"):
        online = OnlinePlanner.from_spec(spec)
        decision = online.start(arena=(0, 0, 1.5, 1.5), start=(0, 0), destination=(1.5, 1.5), budget=9.0,
                                num_nodes=150, seed=3)
        while not decision.done:
            online.observe(decision.waypoint, float(np.sin(3 * decision.waypoint[0])) ** 2)
            decision = online.next_waypoint(decision.waypoint)
        routes.append(online.route)
    assert routes[0] == routes[1] and len(routes[0]) > 5


def test_offripp_and_bc_runs_plan_online_from_their_specs(tmp_path: Path) -> None:
    from offripp.deploy import OnlinePlanner

    bc = tmp_path / "bc-run"
    bc.mkdir()
    (bc / "model.pt").write_bytes(EXPERT.read_bytes())
    for spec in (f"offripp:{offripp_run(tmp_path / 'run')}", f"bc:{bc}"):
        online = OnlinePlanner.from_spec(spec)
        decision = online.start(arena=(0, 0, 1.5, 1.5), start=(0, 0), destination=(1.5, 1.5), budget=9.0,
                                num_nodes=60, seed=2)
        steps = 0
        while not decision.done:
            decision = online.next_waypoint(decision.waypoint)
            steps += 1
            assert steps < 256
        assert decision.destination_reachable, spec
