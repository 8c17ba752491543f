"""``offripp serve`` over real HTTP on 127.0.0.1: the contract, every error path, token
isolation, concurrent missions, and kill -9 followed by a restart."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from _helpers import require_module

require_module("fastapi")
require_module("uvicorn")
httpx = require_module("httpx")

from _serve_helpers import ARENA, EXPERT_SPEC, GATED, OFFRIPP_SPEC, SLOW_RAOR, Gate, ServerProcess  # noqa: E402
from offripp.deploy import MissionConfig, OnlinePlanner  # noqa: E402



@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("serve")
    process = ServerProcess(folder / "state", ["greedy", SLOW_RAOR]).start()
    yield process
    process.kill()


def measure(server: ServerProcess, mission: dict, headers: dict, body: dict | str) -> httpx.Response:
    url = f"/v1/missions/{mission['mission_id']}/measurements"
    if isinstance(body, str):
        return server.client.post(url, headers={**headers, "content-type": "application/json"}, content=body)
    return server.client.post(url, headers=headers, json=body)


def field_of(answer: httpx.Response) -> list[str]:
    return [".".join(str(p) for p in e["loc"]) for e in answer.json()["detail"]]


def test_contract(server: ServerProcess) -> None:
    schema = server.client.get("/openapi.json").json()
    for path in ("/v1/missions", "/v1/missions/{mission_id}/measurements", "/v1/missions/{mission_id}",
                 "/v1/missions/{mission_id}/belief.png", "/v1/health"):
        assert path in schema["paths"]
    health = server.client.get("/v1/health").json()
    assert health["status"] == "ok" and health["planners"] == ["greedy", SLOW_RAOR]

    mission, headers = server.create()
    assert set(mission) == {"mission_id", "token", "waypoint", "remaining_budget", "done"}
    assert mission["remaining_budget"] == 12.0 and not mission["done"]
    answer = measure(server, mission, headers, {"position": mission["waypoint"],
                                                "samples": [{"position": [0.25, 0.25], "value": 0.3}]})
    assert answer.status_code == 200
    data = answer.json()
    assert {"waypoint", "remaining_budget", "done", "cov_trace", "decision_ms"} <= set(data)
    travelled = np.hypot(0.25, 0.25) + np.hypot(*(np.array(mission["waypoint"]) - 0.25))
    assert data["remaining_budget"] == pytest.approx(12.0 - travelled, abs=1e-9)
    assert data["cov_trace"] < 900.0 and data["decision_ms"] > 0

    status = server.client.get(f"/v1/missions/{mission['mission_id']}", headers=headers).json()
    assert status["status"] == "open" and status["planner"] == "greedy" and status["readings"] == 1
    assert status["path"] == [[0.0, 0.0], [0.25, 0.25], mission["waypoint"]]
    assert status["waypoints"] == [mission["waypoint"], data["waypoint"]]
    png = server.client.get(f"/v1/missions/{mission['mission_id']}/belief.png", headers=headers)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG")

    # Drive to the destination: done, then further measurements are refused.
    data, steps = mission, 0
    while not data["done"]:
        data = measure(server, mission, headers, {"position": data["waypoint"]}).json()
        steps += 1
        assert steps < 256
    assert data["waypoint"] == [1.5, 1.5]
    assert measure(server, mission, headers, {"position": [1.5, 1.5]}).status_code == 409
    assert server.client.delete(f"/v1/missions/{mission['mission_id']}", headers=headers).status_code == 200
    assert server.client.get(f"/v1/missions/{mission['mission_id']}", headers=headers).status_code == 404


BAD_MISSIONS = [
    ({"arena": None}, "body.arena"), ({"start": [0.0]}, "body.start"), ({"destination": [2.0, 2.0]}, "body.destination"),
    ({"budget": 0}, "body.budget"), ({"budget": -3}, "body.budget"), ({"budget": 0.5}, "body.budget"),
    ({"budget": "12"}, "body.budget"), ({"arena": [0, 0, 2, 1]}, "body.arena"), ({"planner": "random"}, "body.planner"),
    ({"planner": "offripp.planners.greedy:GreedyPlanner"}, "body.planner"),
    ({"planner": "catnipp:/etc/passwd"}, "body.planner"), ({"num_nodes": 5}, "body.num_nodes"),
    ({"num_nodes": 10**6}, "body.num_nodes"), ({"seed": -1}, "body.seed"), ({"value_range": [1, 1]}, "body.value_range"),
    ({"colour": "red"}, "body.colour"),
]


@pytest.mark.parametrize("change, field", BAD_MISSIONS)
def test_bad_mission_requests_name_the_field(server: ServerProcess, change: dict, field: str) -> None:
    body = {"arena": ARENA, "start": [0.0, 0.0], "destination": [1.5, 1.5], "budget": 12.0, "num_nodes": 40}
    body.update(change)
    if change.get("arena", 1) is None:
        del body["arena"]
    answer = server.client.post("/v1/missions", json=body)
    assert 400 <= answer.status_code < 500, answer.text
    assert field in field_of(answer)


BAD_MEASUREMENTS = [
    ('{"position": [0.1, 0.1], "samples": [', 422, "body"),
    ('{"position": [NaN, 0.1]}', 422, "body.position.0"),
    ('{"position": [0.1, 0.1], "samples": [{"position": [0.2, 0.2], "value": Infinity}]}', 422, "body.samples.0.value"),
    ({"samples": []}, 422, "body.position"),
    ({"position": [1.6, 0.1]}, 422, "body.position"),
    ({"position": [0.1, 0.1], "samples": [{"position": [0.2, -0.5], "value": 0.1}]}, 422, "body.samples.0.position"),
    ({"position": [0.1, 0.1], "samples": [{"position": [0.2, 0.2]}]}, 422, "body.samples.0.value"),
    ({"position": [0.1, 0.1], "travelled": -1}, 422, "body.travelled"),
    ({"position": [0.1, 0.1], "samples": [{"position": [0.2, 0.2], "value": 0.1}] * 10_001}, 422, "body.samples"),
    ('{"position": [0.1, 0.1], "pad": "' + "x" * 3_000_000 + '"}', 413, "body"),
]


@pytest.mark.parametrize("body, status, field", BAD_MEASUREMENTS)
def test_bad_measurements_are_refused_and_leave_the_mission_as_it_was(server: ServerProcess, body, status: int,
                                                                      field: str) -> None:
    # Twin missions (same seed); only the first receives the bad request.
    mission, headers = server.create()
    twin, twin_headers = server.create()
    answer = measure(server, mission, headers, body)
    assert answer.status_code == status, answer.text
    assert field in field_of(answer)
    good = {"position": mission["waypoint"], "samples": [{"position": [0.02, 0.03], "value": 0.7}]}
    first, second = measure(server, mission, headers, good).json(), measure(server, twin, twin_headers, good).json()
    for key in ("waypoint", "remaining_budget", "cov_trace"):
        assert first[key] == second[key]


def test_auth_unknown_missions_and_spent_budgets(server: ServerProcess) -> None:
    mission, headers = server.create()
    other, other_headers = server.create()
    url = f"/v1/missions/{mission['mission_id']}"
    assert server.client.get(url).status_code == 401
    assert server.client.get(url, headers={"Authorization": "Basic abc"}).status_code == 401
    assert server.client.get(url, headers=other_headers).status_code == 404  # another mission's token
    assert server.client.get(url, headers={"Authorization": "Bearer not-a-token"}).status_code == 404
    assert server.client.get("/v1/missions/doesnotexist", headers=headers).status_code == 404
    assert server.client.post("/v1/missions/doesnotexist/measurements", headers=headers,
                              json={"position": [0, 0]}).status_code == 404
    assert server.client.get("/v1/missions", headers=headers).json() == {"missions": [mission["mission_id"]]}
    assert server.client.get("/v1/missions", headers=other_headers).json() == {"missions": [other["mission_id"]]}
    assert server.client.delete(url, headers=other_headers).status_code == 404
    # The odometer reports the whole budget driven: the answer says so, and the robot is
    # still led home (the next node on the shortest path each time), not stranded.
    spent = measure(server, mission, headers, {"position": [0.1, 0.1], "travelled": 12.0}).json()
    assert spent["remaining_budget"] == 0.0 and not spent["destination_reachable"]
    online = OnlinePlanner.from_spec("greedy", seed=3)
    online.start(arena=ARENA, start=[0, 0], destination=[1.5, 1.5], budget=12.0, num_nodes=100, seed=3)
    home = online.belief.graph.shortest_path(spent["node"], 0)
    data, steps = spent, 0
    while not data["done"]:
        answer = measure(server, mission, headers, {"position": data["waypoint"]})
        assert answer.status_code == 200, answer.text
        data = answer.json()
        steps += 1
        assert data["node"] == home[min(steps, len(home) - 1)] and data["remaining_budget"] == 0.0
    assert data["waypoint"] == [1.5, 1.5] and steps == len(home)  # the last one reports arriving


def test_a_slow_decision_does_not_block_other_missions(tmp_path: Path) -> None:
    gate = Gate(tmp_path / "gate")
    server = ServerProcess(tmp_path / "state", ["greedy", GATED], env=gate.env()).start()
    try:
        slow, slow_headers = server.create(planner=GATED)
        fast, fast_headers = server.create()
        answers: list[int] = []

        def slow_request() -> None:
            with httpx.Client(base_url=server.url, timeout=60) as client:
                answers.append(client.post(f"/v1/missions/{slow['mission_id']}/measurements", headers=slow_headers,
                                           json={"position": slow["waypoint"]}).status_code)

        gate.arm()
        thread = threading.Thread(target=slow_request)
        thread.start()
        gate.wait_entered()  # the slow decision is running, and stays so until the gate opens
        data = fast
        for _ in range(5):
            data = measure(server, fast, fast_headers, {"position": data["waypoint"]}).json()
        assert thread.is_alive() and not answers, "the greedy mission waited for the slow decision"
        gate.release()
        thread.join(timeout=60)
        assert answers == [200]
    finally:
        server.kill()


def test_kill_9_and_restart_continue_every_open_mission_exactly(tmp_path: Path) -> None:
    planners = [EXPERT_SPEC, OFFRIPP_SPEC, "greedy"]
    first = ServerProcess(tmp_path / "state", planners).start()
    rng = np.random.default_rng(0)
    missions = []
    try:
        for spec in planners:
            mission, headers = first.create(planner=spec, seed=11)
            bodies, data = [], mission
            for _ in range(6):
                here = (np.asarray(data["waypoint"]) + rng.normal(0, 0.01, 2)).clip(0, 1.5).tolist()
                body = {"position": here, "samples": [{"position": here, "value": float(rng.random())}]}
                bodies.append(body)
                data = measure(first, mission, headers, body).json()
            missions.append((spec, mission, headers, bodies))
    finally:
        first.kill()  # SIGKILL: no shutdown handler runs
    second = ServerProcess(tmp_path / "state", planners, port=first.port).start()
    try:
        for spec, mission, headers, bodies in missions:
            nxt = {"position": [0.7, 0.7], "samples": [{"position": [0.6, 0.7], "value": 0.4}]}
            answer = measure(second, mission, headers, nxt).json()
            # The same mission in-process, never interrupted.
            online = OnlinePlanner.from_spec(spec, seed=11, config=MissionConfig(alpha=1e-4))
            online.start(arena=ARENA, start=[0, 0], destination=[1.5, 1.5], budget=12.0, num_nodes=100, seed=11,
                         value_range=[0.0, 1.0])
            for body in bodies + [nxt]:
                for sample in body["samples"]:
                    online.observe(sample["position"], sample["value"])
                expected = online.next_waypoint(body["position"])
            assert answer["waypoint"] == list(expected.waypoint), spec
            assert answer["remaining_budget"] == expected.remaining_budget
            assert answer["cov_trace"] == expected.cov_trace
            status = second.client.get(f"/v1/missions/{mission['mission_id']}", headers=headers).json()
            assert status["decisions"] == 8 and len(status["path"]) == 1 + 2 * 7
    finally:
        second.kill()


def test_openapi_document_is_json_and_names_the_bearer_scheme(server: ServerProcess) -> None:
    schema = json.loads(server.client.get("/openapi.json").text)
    assert "HTTPBearer" in json.dumps(schema["components"]["securitySchemes"])


def test_chunked_bodies_are_limited_too(server: ServerProcess) -> None:
    mission, headers = server.create()
    url = f"/v1/missions/{mission['mission_id']}/measurements"
    headers = {**headers, "content-type": "application/json"}

    def chunks(*parts: bytes):
        yield from parts  # no Content-Length: sent chunked

    big = server.client.post(url, headers=headers, content=chunks(b'{"position": [0.1, 0.1], "pad": "',
                                                                   b"x" * 3_000_000, b'"}'))
    assert big.status_code == 413
    body = json.dumps({"position": mission["waypoint"]}).encode()
    small = server.client.post(url, headers=headers, content=chunks(body[:5], body[5:]))
    assert small.status_code == 200, small.text
