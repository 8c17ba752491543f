"""``offripp sim-robot``: a simulated robot in the loop with the online planner.

The robot is a unicycle (x, y, heading) on a square arena of side L metres. Between
decisions it drives to the planner's waypoint with a proportional heading controller:
turn rate ``k_turn * heading error`` clipped at ``turn_rate``, forward speed ``speed *
max(0, cos(heading error))`` (it slows down to turn), and stops within ``arrival_radius``.
It steers by its *odometry*, which is noisy:

* odometry drift ``drift``: every step of length ds adds N(0, drift^2 ds) to the estimated
  heading (rad per sqrt(metre): a random walk that grows with the distance driven) and
  N(0, (drift ds)^2) to the estimated distance; the robot reports its estimated position
  and its odometer distance (``travelled``), as a real one would;
* reading noise ``noise``: every reading is the ground truth at the *true* position plus
  N(0, (noise (hi - lo))^2), taken at ``reading_rate`` Hz along the real path and tagged
  with the *estimated* position.

The ground truth is the light field of the seeded instance ``Instance.sample(seed)``
(the evaluation protocol's draw) scaled to the arena: value(p) = lo + (hi - lo) f(p / L).
Metrics at the end of a mission: the planner's final Tr(P) and the RMSE of its GP mean
(normalised units) against the ground truth on the 30 x 30 grid, as ``offripp evaluate``
reports them, plus the true path length and whether the robot reached the destination.

Either in process (:class:`LocalLink`, an :class:`~offripp.deploy.OnlinePlanner`) or
through a running ``offripp serve`` (:class:`ServerLink`, httpx).
"""

from __future__ import annotations

import csv
import itertools
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
from tqdm.auto import tqdm

from offripp.config import ConfigBase, ConfigError
from offripp.deploy.online import MissionConfig, OnlinePlanner
from offripp.envs.light import GaussianMixtureField, Instance, evaluation_grid, evaluation_seed

VALUE_RANGE = (0.0, 1000.0)  # raw reading units (e.g. lux); the planner normalises them


@dataclass
class RobotConfig(ConfigBase):
    """The simulated robot (SI units)."""

    speed: float = 0.2  # m/s, top forward speed
    turn_rate: float = 2.0  # rad/s, top turn rate
    k_turn: float = 4.0  # 1/s, heading controller gain
    reading_rate: float = 5.0  # Hz
    dt: float = 0.05  # s, integration step
    arrival_radius: float = 0.005  # m (well inside the planner's 3 cm arrival tolerance)
    max_leg_s: float = 120.0  # s, a leg that takes longer ends where the robot is

    def validate(self) -> None:
        if min(self.speed, self.turn_rate, self.k_turn, self.reading_rate, self.dt, self.arrival_radius,
               self.max_leg_s) <= 0:
            raise ConfigError("RobotConfig: every setting must be positive")


@dataclass
class SweepConfig(ConfigBase):
    """One ``sim-robot`` sweep: reading noise x odometry drift, ``episodes`` instances each."""

    planner: str = "greedy"
    arena: float = 1.5  # side, metres
    budget: float = 12.0  # metres
    num_nodes: int = 400
    episodes: int = 1
    seed: int = 0
    noise: tuple[float, ...] = (0.0, 0.05, 0.1)  # reading noise std, fraction of the value range
    drift: tuple[float, ...] = (0.0, 0.02, 0.05)  # rad / sqrt(m) heading random walk (and relative distance error)
    server: str | None = None
    alpha: float = 1e-4  # GP reading noise variance of in-process missions (a service uses its own)

    def validate(self) -> None:
        if self.alpha <= 0:
            raise ConfigError("SweepConfig.alpha must be > 0")
        if self.arena <= 0 or self.budget <= 0 or self.episodes < 1:
            raise ConfigError("SweepConfig: arena, budget and episodes must be positive")
        if any(v < 0 for v in self.noise + self.drift):
            raise ConfigError("SweepConfig: noise and drift must be >= 0")


class PlannerLink(Protocol):
    """How the robot talks to its planner (in process or over HTTP)."""

    def start(self, request: dict[str, Any]) -> dict[str, Any]: ...

    def measure(self, position: list[float], samples: list[dict[str, Any]], travelled: float) -> dict[str, Any]: ...

    def grid_mean(self) -> np.ndarray: ...

    def close(self) -> None: ...


class LocalLink:
    """An :class:`OnlinePlanner` in this process."""

    def __init__(self, spec: str, seed: int = 0, config: MissionConfig | None = None) -> None:
        self.online = OnlinePlanner.from_spec(spec, seed=seed, config=config)

    def start(self, request: dict[str, Any]) -> dict[str, Any]:
        return self.online.start(**request).to_dict()

    def measure(self, position: list[float], samples: list[dict[str, Any]], travelled: float) -> dict[str, Any]:
        for sample in samples:
            self.online.observe(sample["position"], sample["value"])
        return self.online.next_waypoint(position, travelled=travelled).to_dict()

    def grid_mean(self) -> np.ndarray:
        """Normalised GP mean on the evaluation grid."""
        return np.asarray(self.online.belief.grid_mean, dtype=np.float64)

    def close(self) -> None:
        pass


class ServerLink:
    """A mission on a running ``offripp serve`` (``url``).

    Every measurements request carries its number ``seq``; a request whose answer is lost
    (timeout, dropped connection) is sent again with the same number up to ``retries``
    times, and the service answers a repeat with its recorded answer, so nothing is
    applied twice. A 429 is retried after its ``Retry-After``."""

    def __init__(self, url: str, spec: str | None = None, timeout: float = 120.0, retries: int = 3) -> None:
        import httpx  # the optional serve dependency

        self.client = httpx.Client(base_url=url.rstrip("/"), timeout=timeout)
        self.spec, self.retries, self.seq = spec, retries, 0
        self._transport_errors = (httpx.TransportError,)

    def _post(self, url: str, **kwargs: Any) -> Any:
        """POST with retries on lost answers and on 429."""
        for attempt in range(self.retries + 1):
            try:
                answer = self.client.post(url, **kwargs)
            except self._transport_errors:
                if attempt == self.retries:
                    raise
                time.sleep(0.2 * (attempt + 1))
                continue
            if answer.status_code != 429 or attempt == self.retries:
                return answer
            time.sleep(min(float(answer.headers.get("retry-after", 1)), 10.0))
        raise AssertionError("unreachable")

    def _check(self, answer: Any) -> dict[str, Any]:
        if answer.status_code >= 400:
            raise RuntimeError(f"planning service answered {answer.status_code}: {answer.text}")
        return answer.json()

    def start(self, request: dict[str, Any]) -> dict[str, Any]:
        body = {**request, "start": list(request["start"]), "destination": list(request["destination"]),
                "arena": list(request["arena"]), "value_range": list(request["value_range"])}
        if self.spec:
            body["planner"] = self.spec
        created = self._check(self._post("/v1/missions", json=body))
        self.mission, self.headers = created["mission_id"], {"Authorization": f"Bearer {created['token']}"}
        self.seq = 0
        created["waypoint"] = tuple(created["waypoint"])
        return created

    def measure(self, position: list[float], samples: list[dict[str, Any]], travelled: float) -> dict[str, Any]:
        self.seq += 1
        answer = self._check(self._post(f"/v1/missions/{self.mission}/measurements", headers=self.headers,
                                        json={"position": position, "samples": samples, "travelled": travelled,
                                              "seq": self.seq}))
        answer["waypoint"] = tuple(answer["waypoint"])
        return answer

    def grid_mean(self) -> np.ndarray:
        belief = self._check(self.client.get(f"/v1/missions/{self.mission}/belief.json", headers=self.headers))
        low, high = VALUE_RANGE
        return (np.asarray(belief["mean"]) - low) / (high - low)

    def close(self) -> None:
        self.client.close()


@dataclass
class RunResult:
    """One simulated mission."""

    noise: float
    drift: float
    episode: int
    seed: int
    cov_trace: float
    rmse: float
    reached: bool
    decisions: int
    readings: int
    true_path_m: float
    odometry_error_m: float  # distance between the estimated and the true final position


class SimulatedRobot:
    """The unicycle, its odometry and its light sensor on one instance's field."""

    def __init__(self, field: GaussianMixtureField, side: float, robot: RobotConfig, noise: float, drift: float,
                 rng: np.random.Generator) -> None:
        self.field, self.side, self.robot = field, side, robot
        self.noise, self.drift, self.rng = noise, drift, rng
        self.true_path: list[tuple[float, float]] = []
        self.estimated_path: list[tuple[float, float]] = []

    def reset(self, start: Sequence[float], heading: float) -> None:
        self.pose = np.array([start[0], start[1], heading], dtype=np.float64)  # true
        self.estimate = self.pose.copy()  # odometry
        self.true_path = [tuple(self.pose[:2])]
        self.estimated_path = [tuple(self.estimate[:2])]
        self._since_reading = 0.0

    def reading(self) -> float:
        """A noisy reading of the ground truth at the true position (raw units)."""
        low, high = VALUE_RANGE
        value = low + (high - low) * float(self.field(self.pose[None, :2] / self.side)[0])
        return value + float(self.rng.normal(0.0, self.noise * (high - low))) if self.noise else value

    def reported(self) -> list[float]:
        """The estimated position, kept inside the arena (the robot knows its walls)."""
        return np.clip(self.estimate[:2], 0.0, self.side).tolist()

    def drive_to(self, waypoint: Sequence[float]) -> tuple[list[dict[str, Any]], float]:
        """Drive (by odometry) to ``waypoint``; returns the readings taken on the way and
        the odometer distance."""
        robot = self.robot
        samples: list[dict[str, Any]] = []
        odometer = 0.0
        period = 1.0 / robot.reading_rate
        target = np.asarray(waypoint, dtype=np.float64)
        for _ in range(int(robot.max_leg_s / robot.dt)):
            offset = target - self.estimate[:2]
            if math.hypot(*offset) < robot.arrival_radius:
                break
            error = (math.atan2(offset[1], offset[0]) - self.estimate[2] + math.pi) % (2 * math.pi) - math.pi
            turn = float(np.clip(robot.k_turn * error, -robot.turn_rate, robot.turn_rate))
            speed = robot.speed * max(0.0, math.cos(error))
            speed = min(speed, math.hypot(*offset) / robot.dt)  # do not overshoot in one step
            step = speed * robot.dt
            # True motion; the walls stop the robot.
            self.pose[2] += turn * robot.dt
            self.pose[:2] = np.clip(self.pose[:2] + step * np.array([math.cos(self.pose[2]), math.sin(self.pose[2])]),
                                    0.0, self.side)
            # Odometry: the commanded motion with a heading random walk and a distance error.
            measured = step * (1.0 + self.drift * float(self.rng.normal())) if self.drift else step
            self.estimate[2] += turn * robot.dt + (self.drift * math.sqrt(step) * float(self.rng.normal())
                                                   if self.drift else 0.0)
            self.estimate[:2] += measured * np.array([math.cos(self.estimate[2]), math.sin(self.estimate[2])])
            odometer += abs(measured)
            self.true_path.append(tuple(self.pose[:2]))
            self.estimated_path.append(tuple(self.estimate[:2]))
            self._since_reading += robot.dt
            if self._since_reading >= period:
                self._since_reading -= period
                samples.append({"position": self.reported(), "value": self.reading()})
        return samples, odometer


def run_mission(link: PlannerLink, sweep: SweepConfig, robot: RobotConfig, noise: float, drift: float,
                episode: int, frames: list[np.ndarray] | None = None) -> RunResult:
    """One mission of the robot on instance ``episode`` with its planner ``link``."""
    seed = evaluation_seed(sweep.seed, episode)
    side = sweep.arena
    instance = Instance.sample(seed, sweep.num_nodes, budget=sweep.budget / side, start=(0.0, 0.0),
                               destination=(1.0, 1.0))
    field = GaussianMixtureField(instance.field_means, instance.field_sigmas)
    rng = np.random.default_rng([seed, int(noise * 1e6), int(drift * 1e6)])
    sim = SimulatedRobot(field, side, robot, noise, drift, rng)
    start, destination = (0.0, 0.0), (side, side)
    sim.reset(start, heading=math.pi / 4)
    answer = link.start({"arena": (0.0, 0.0, side, side), "start": start, "destination": destination,
                         "budget": sweep.budget, "num_nodes": sweep.num_nodes, "seed": seed,
                         "value_range": VALUE_RANGE})
    decisions, readings = 1, 0
    while not answer["done"] and decisions < 512:
        samples, odometer = sim.drive_to(answer["waypoint"])
        readings += len(samples)
        answer = link.measure(sim.reported(), samples, odometer)
        decisions += 1
        if frames is not None:
            frames.append(_frame(sim, link.grid_mean(), answer, side))
    truth = field(evaluation_grid())
    rmse = float(np.sqrt(np.mean((link.grid_mean() - truth) ** 2)))
    true_path = np.asarray(sim.true_path)
    return RunResult(noise=noise, drift=drift, episode=episode, seed=seed, cov_trace=float(answer["cov_trace"]),
                     rmse=rmse, reached=bool(math.hypot(*(true_path[-1] - destination)) < 0.1 * side),
                     decisions=decisions, readings=readings,
                     true_path_m=float(np.hypot(*np.diff(true_path, axis=0).T).sum()),
                     odometry_error_m=float(math.hypot(*(sim.estimate[:2] - sim.pose[:2]))))


def _frame(sim: SimulatedRobot, mean: np.ndarray, answer: dict[str, Any], side: float) -> np.ndarray:
    # Imported here: matplotlib is only needed when a GIF is asked for.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from offripp.envs.light.render import figure_to_array

    figure = Figure(figsize=(4, 4), dpi=72)
    FigureCanvasAgg(figure)
    axis = figure.subplots()
    size = int(round(math.sqrt(len(mean))))
    axis.imshow(mean.reshape(size, size).T, origin="lower", extent=(0, side, 0, side), cmap="viridis", vmin=0, vmax=1)
    true, estimated = np.asarray(sim.true_path), np.asarray(sim.estimated_path)
    axis.plot(true[:, 0], true[:, 1], "w-", lw=1.2, label="true path")
    axis.plot(estimated[:, 0], estimated[:, 1], "r--", lw=0.8, label="odometry")
    axis.plot(*answer["waypoint"], "r*", ms=10)
    axis.set_title(f"Tr(P) {answer['cov_trace']:.1f}", fontsize=9)
    axis.legend(loc="upper left", fontsize=7)
    return figure_to_array(figure)


def run_sweep(sweep: SweepConfig, robot: RobotConfig, out: str | Path, gif: bool = False,
              progress: bool = True) -> str:
    """Run every (noise, drift, episode); write ``sweep.csv`` and ``sweep.png`` to ``out``;
    return a Markdown table of the means per cell."""
    sweep.validate()
    robot.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = list(itertools.product(sweep.noise, sweep.drift, range(sweep.episodes)))
    results: list[RunResult] = []
    frames: list[np.ndarray] = []
    for index, (noise, drift, episode) in enumerate(tqdm(cells, desc="sim-robot", disable=not progress)):
        seed = evaluation_seed(sweep.seed, episode)
        link: PlannerLink = (ServerLink(sweep.server, sweep.planner if sweep.planner else None) if sweep.server
                             else LocalLink(sweep.planner, seed=seed, config=MissionConfig(alpha=sweep.alpha)))
        try:
            results.append(run_mission(link, sweep, robot, noise, drift, episode,
                                       frames if gif and index == 0 else None))
        finally:
            link.close()
    with (out / "sweep.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(asdict(results[0])))
        writer.writeheader()
        writer.writerows(asdict(r) for r in results)
    _plot(results, sweep, out / "sweep.png")
    if gif and frames:
        from PIL import Image

        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(out / "run.gif", save_all=True, append_images=images[1:], duration=250, loop=0)
    return format_sweep(results)


def format_sweep(results: Sequence[RunResult]) -> str:
    """Markdown table: mean Tr(P), RMSE and reach rate per (noise, drift) cell."""
    lines = ["| reading noise | odometry drift | Tr(P) | RMSE | reached | final odometry error (m) |",
             "|---:|---:|---:|---:|---:|---:|"]
    for key, group in itertools.groupby(sorted(results, key=lambda r: (r.noise, r.drift)),
                                        key=lambda r: (r.noise, r.drift)):
        rows = list(group)
        lines.append(f"| {key[0]:g} | {key[1]:g} | {np.mean([r.cov_trace for r in rows]):.2f} | "
                     f"{np.mean([r.rmse for r in rows]):.4f} | {np.mean([r.reached for r in rows]):.0%} | "
                     f"{np.mean([r.odometry_error_m for r in rows]):.3f} |")
    return "\n".join(lines)


def _plot(results: Sequence[RunResult], sweep: SweepConfig, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(9, 3.6), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, 2)
    for drift in sweep.drift:
        rows = [r for r in results if r.drift == drift]
        noises = sorted({r.noise for r in rows})
        for axis, metric in zip(axes, ("cov_trace", "rmse")):
            means = [np.mean([getattr(r, metric) for r in rows if r.noise == n]) for n in noises]
            axis.plot(noises, means, "o-", label=f"drift {drift:g} rad/√m")
    axes[0].set_ylabel("final Tr(P)")
    axes[1].set_ylabel("RMSE (normalised)")
    for axis in axes:
        axis.set_xlabel("reading noise (fraction of range)")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    figure.suptitle(f"sim-robot: {sweep.planner}, {sweep.arena:g} m arena, budget {sweep.budget:g} m, "
                    f"{sweep.episodes} instance(s) per point", fontsize=9)
    figure.tight_layout()
    figure.savefig(path)


__all__ = ["LocalLink", "RobotConfig", "RunResult", "ServerLink", "SimulatedRobot", "SweepConfig", "format_sweep",
           "run_mission", "run_sweep"]
