"""A real ``offripp serve`` process on 127.0.0.1 for the service tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from _helpers import require_module

httpx = require_module("httpx")  # the serve extra; tests that need a server skip without it

ROOT = Path(__file__).resolve().parents[1]
EXPERT_SPEC = "catnipp:models/light/catnipp-expert.pt"
OFFRIPP_SPEC = "offripp:models/offripp/light-expert"  # the deploy commands' default planner
# A decision of several seconds on one core (the reference engine: RAOr's compiled fill would
# make it ~3x shorter), for tests that need a request that is still running.
SLOW_RAOR = "raor:iterations=800,engine=reference"
# A decision that runs exactly while the test holds its gate (tests/_gated_planner.py).
GATED = "_gated_planner:Gated"
ARENA = [0.0, 0.0, 1.5, 1.5]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """``python -m offripp.cli serve`` in a subprocess; ``client`` talks to it over HTTP."""

    def __init__(self, state_dir: Path, planners: list[str], port: int | None = None, args: tuple[str, ...] = (),
                 env: dict[str, str] | None = None) -> None:
        self.state_dir, self.planners, self.args, self.env = state_dir, planners, tuple(args), env or {}
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None

    def start(self, timeout: float = 90.0) -> "ServerProcess":
        command = [sys.executable, "-m", "offripp.cli", "serve", "--port", str(self.port),
                   "--state-dir", str(self.state_dir)]
        for spec in self.planners:
            command += ["--planner", spec]
        command += list(self.args)
        self.log = open(self.state_dir.parent / f"serve-{self.port}.log", "ab")
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", **self.env}
        self.process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"offripp serve exited with {self.process.returncode}; see {self.log.name}")
            try:
                if httpx.get(self.url + "/v1/health", timeout=1.0).status_code == 200:
                    self.client = httpx.Client(base_url=self.url, timeout=60.0)
                    return self
            except httpx.TransportError:
                time.sleep(0.2)
        self.process.kill()  # a server that never answered does not outlive the test
        self.process.wait(timeout=30)
        raise RuntimeError(f"offripp serve did not answer within {timeout} s; see {self.log.name}")

    def log_text(self) -> str:
        return (self.state_dir.parent / f"serve-{self.port}.log").read_text(errors="replace")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(sig)
            self.process.wait(timeout=30)
        self.log.close()

    def create(self, headers: dict | None = None, **overrides) -> tuple[dict, dict]:
        """A mission; returns (answer, auth headers). ``headers``: of the creation request
        (an admin token)."""
        body = {"arena": ARENA, "start": [0.0, 0.0], "destination": [1.5, 1.5], "budget": 12.0,
                "num_nodes": 100, "seed": 3, **overrides}
        answer = self.client.post("/v1/missions", json=body, headers=headers)
        assert answer.status_code == 201, answer.text
        data = answer.json()
        return data, {"Authorization": f"Bearer {data['token']}"}


class Gate:
    """The gate of :data:`GATED` decisions in one folder: pass ``env()`` to the ServerProcess,
    ``arm()`` before the request, ``wait_entered()`` to know its decision is running, and
    ``release()`` to let it finish."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def env(self) -> dict[str, str]:
        return {"PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")]), "OFFRIPP_TEST_GATE": str(self.folder)}

    def arm(self) -> None:
        (self.folder / "entered").unlink(missing_ok=True)
        (self.folder / "armed").touch()

    def wait_entered(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not (self.folder / "entered").exists():
            if time.monotonic() > deadline:
                raise AssertionError(f"no gated decision started within {timeout} s")
            time.sleep(0.01)

    def release(self) -> None:
        (self.folder / "armed").unlink(missing_ok=True)
