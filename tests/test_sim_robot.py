"""``offripp sim-robot``: the unicycle's limits and odometry, readings at a fixed rate, the
sweep's outputs, and the same mission in process and through ``offripp serve``."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from offripp.cli import main
from offripp.deploy.sim_robot import (VALUE_RANGE, LocalLink, RobotConfig, SimulatedRobot, SweepConfig, run_mission,
                                      run_sweep)
from offripp.envs.light import GaussianMixtureField

FIELD = GaussianMixtureField(np.array([[0.5, 0.5]]), np.array([[0.1, 0.1]]))


def test_unicycle_respects_speed_and_turn_limits_and_reads_at_a_fixed_rate() -> None:
    robot = RobotConfig(speed=0.25, turn_rate=1.0, reading_rate=4.0, dt=0.05)
    sim = SimulatedRobot(FIELD, 1.5, robot, noise=0.0, drift=0.0, rng=np.random.default_rng(0))
    sim.reset((0.2, 0.2), heading=math.pi)  # facing away: it must turn first
    samples, odometer = sim.drive_to((1.2, 0.7))
    path = np.asarray(sim.true_path)
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert steps.max() <= robot.speed * robot.dt + 1e-12
    headings = np.unwrap(np.arctan2(*np.diff(path, axis=0).T[::-1])[steps > 1e-9])
    assert np.abs(np.diff(headings)).max() <= robot.turn_rate * robot.dt + 1e-9
    assert np.hypot(*(path[-1] - (1.2, 0.7))) < robot.arrival_radius
    # Without drift odometry is exact; readings come every 1 / 4 s of driving.
    assert odometer == pytest.approx(steps.sum())
    assert sim.estimated_path[-1] == pytest.approx(sim.true_path[-1])
    assert len(samples) == int((len(path) - 1) * robot.dt * robot.reading_rate)
    low, high = VALUE_RANGE
    for sample in samples[:5]:
        expected = low + (high - low) * FIELD(np.asarray(sample["position"])[None] / 1.5)[0]
        assert sample["value"] == pytest.approx(expected)


def test_odometry_drift_and_reading_noise_perturb_what_the_robot_reports() -> None:
    sim = SimulatedRobot(FIELD, 1.5, RobotConfig(), noise=0.1, drift=0.1, rng=np.random.default_rng(1))
    sim.reset((0.2, 0.2), heading=0.0)
    samples, odometer = sim.drive_to((1.3, 1.2))
    true_length = np.hypot(*np.diff(np.asarray(sim.true_path), axis=0).T).sum()
    assert np.hypot(*(np.asarray(sim.estimated_path[-1]) - sim.pose[:2])) > 1e-3
    assert odometer != pytest.approx(true_length, rel=1e-6)
    low, high = VALUE_RANGE
    errors = [s["value"] - (low + (high - low) * FIELD(np.asarray(s["position"])[None] / 1.5)[0]) for s in samples]
    assert np.std(errors) > 10.0  # 10% of a 1000-unit range, plus the position error


def test_sweep_writes_csv_plot_and_gif(tmp_path: Path) -> None:
    sweep = SweepConfig(planner="greedy", num_nodes=80, noise=(0.0, 0.1), drift=(0.0, 0.05))
    table = run_sweep(sweep, RobotConfig(), tmp_path, gif=True, progress=False)
    rows = list(csv.DictReader((tmp_path / "sweep.csv").open()))
    assert len(rows) == 4 and table.count("\n") == 5
    clean = next(r for r in rows if float(r["noise"]) == 0 and float(r["drift"]) == 0)
    assert clean["reached"] == "True" and float(clean["odometry_error_m"]) < 0.01
    assert 0 < float(clean["cov_trace"]) < 900 and 0 < float(clean["rmse"]) < 1
    assert all(float(r["true_path_m"]) <= 12.0 + 0.1 for r in rows)
    for name in ("sweep.png", "run.gif"):
        assert (tmp_path / name).read_bytes()[:3] in (b"\x89PN", b"GIF")


def test_cli_sim_robot(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["sim-robot", "--planner", "greedy", "--nodes", "60", "--noise", "0.05", "--drift", "0.02",
                 "--out", str(tmp_path), "--quiet"]) == 0
    assert "| 0.05 | 0.02 |" in capsys.readouterr().out


def test_through_the_service_the_mission_is_the_in_process_one(tmp_path: Path) -> None:
    sweep = SweepConfig(planner="greedy", num_nodes=80)
    local = run_mission(LocalLink("greedy", seed=0), sweep, RobotConfig(), 0.05, 0.02, 0)
    from _serve_helpers import ServerProcess  # skips without the serve extra
    from offripp.deploy.sim_robot import ServerLink

    server = ServerProcess(tmp_path / "state", ["greedy"]).start()
    try:
        remote = run_mission(ServerLink(server.url, "greedy"), sweep, RobotConfig(), 0.05, 0.02, 0)
    finally:
        server.kill()
    assert remote.decisions == local.decisions and remote.readings == local.readings
    assert remote.cov_trace == pytest.approx(local.cov_trace, rel=1e-12)
    assert remote.rmse == pytest.approx(local.rmse, rel=1e-9)
