"""``offripp serve`` under concurrency, faults and abuse, over real HTTP on 127.0.0.1: one
state per mission (concurrent posts, after a restart and after cache eviction), deletes
that stay deleted, idempotent requests (also across kill -9 in the middle of a request),
one process per state directory, saved belief settings, old logs, limits and the admin
token."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from _helpers import require_module

require_module("fastapi")
require_module("uvicorn")
httpx = require_module("httpx")

from _serve_helpers import ARENA, GATED, OFFRIPP_SPEC, ROOT, SLOW_RAOR, Gate, ServerProcess  # noqa: E402
from offripp.config import ConfigError  # noqa: E402
from offripp.deploy import MissionConfig, OnlinePlanner  # noqa: E402
from offripp.deploy.commands import SERVE_LIMITS  # noqa: E402
from offripp.deploy.service import MeasurementsRequest, MissionRequest, PlanningService, ServiceConfig  # noqa: E402
from offripp.deploy.store import token_digest  # noqa: E402



def url_of(mission: dict, suffix: str = "/measurements") -> str:
    return f"/v1/missions/{mission['mission_id']}{suffix}"


def random_body(rng: np.random.Generator) -> dict:
    here = rng.uniform(0.05, 1.45, 2).tolist()
    return {"position": here, "samples": [{"position": rng.uniform(0.05, 1.45, 2).tolist(),
                                           "value": float(rng.random())} for _ in range(3)]}


def post_all(server: ServerProcess, mission: dict, headers: dict, bodies: list[dict], threads: int = 8) -> list:
    def one(body: dict) -> httpx.Response:
        with httpx.Client(base_url=server.url, timeout=60) as client:
            return client.post(url_of(mission), headers=headers, json=body)

    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(one, bodies))


def state_of(server: ServerProcess, mission: dict, headers: dict) -> dict:
    answer = server.client.get(url_of(mission, ""), headers=headers)
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_concurrent_posts_keep_one_state_also_after_a_restart_and_cache_eviction(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    args = ("--cached-missions", "2", "--mission-burst", "100")
    first = ServerProcess(tmp_path / "state", ["greedy"], args=args).start()
    try:
        missions = [first.create(seed=20 + i, budget=60.0) for i in range(4)]  # twice the cache
        # Concurrent posts on all four missions at once: each request of a mission runs on
        # its one state, whichever copy the cache holds.
        bodies = [(m, random_body(rng)) for _ in range(6) for m in missions]
        with ThreadPoolExecutor(12) as pool:
            answers = list(pool.map(lambda mb: httpx.post(first.url + url_of(mb[0][0]), headers=mb[0][1],
                                                          json=mb[1], timeout=60), bodies))
        assert [a.status_code for a in answers] == [200] * len(bodies), [a.text for a in answers if a.status_code != 200]
        live = [state_of(first, m, h) for m, h in missions]
        assert [s["seq"] for s in live] == [6] * 4 and [s["decisions"] for s in live] == [7] * 4
        # Each answered seq was used once per mission: requests were applied one after the other.
        for mission, _ in missions:
            seqs = sorted(a.json()["seq"] for (m, _), a in zip(bodies, answers) if m[0] is mission)
            assert seqs == list(range(1, 7))
    finally:
        first.kill()
    second = ServerProcess(tmp_path / "state", ["greedy"], port=first.port, args=args).start()
    try:
        for (mission, headers), before in zip(missions, live):
            replayed = state_of(second, mission, headers)  # rebuilt from the log alone
            for key in ("cov_trace", "remaining_budget", "path", "waypoints", "readings"):
                assert replayed[key] == before[key], key
        # Right after the restart (nothing in memory), concurrent posts on one mission.
        mission, headers = missions[0]
        answers = post_all(second, mission, headers, [random_body(rng) for _ in range(8)])
        assert [a.status_code for a in answers] == [200] * 8, [a.text for a in answers]
        assert sorted(a.json()["seq"] for a in answers) == list(range(7, 15))
        live = state_of(second, mission, headers)
    finally:
        second.kill()
    third = ServerProcess(tmp_path / "state", ["greedy"], port=first.port, args=args).start()
    try:
        replayed = state_of(third, mission, headers)
        assert replayed["cov_trace"] == live["cov_trace"] and replayed["path"] == live["path"]
    finally:
        third.kill()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    process = ServerProcess(tmp_path_factory.mktemp("robust") / "state", ["greedy", OFFRIPP_SPEC],
                            args=("--mission-burst", "200", "--mission-rate", "100")).start()
    yield process
    process.kill()


def test_sequence_numbers_make_retries_harmless(server: ServerProcess) -> None:
    mission, headers = server.create()
    body = {"position": [0.3, 0.2], "samples": [{"position": [0.1, 0.1], "value": 0.4}], "seq": 1}
    first = server.client.post(url_of(mission), headers=headers, json=body).json()
    again = server.client.post(url_of(mission), headers=headers, json=body).json()
    assert again.pop("repeated") and not first.pop("repeated")
    assert again == first  # the recorded answer: the budget was charged once
    assert state_of(server, mission, headers)["seq"] == 1
    gap = server.client.post(url_of(mission), headers=headers, json={**body, "seq": 3})
    assert gap.status_code == 409 and "expected seq 2" in gap.json()["detail"][0]["msg"]
    assert gap.json()["detail"][0]["loc"] == ["body", "seq"]
    other = server.client.post(url_of(mission), headers=headers, json={**body, "position": [0.4, 0.2]})
    assert other.status_code == 409  # seq 1 was another request
    plain = server.client.post(url_of(mission), headers=headers, json={"position": first["waypoint"]})
    assert plain.status_code == 200 and plain.json()["seq"] == 2  # no seq: applied, as before
    third = server.client.post(url_of(mission), headers=headers, json={"position": [0.5, 0.5], "seq": 3})
    assert third.status_code == 200 and third.json()["seq"] == 3
    status = state_of(server, mission, headers)
    assert status["seq"] == 3 and status["decisions"] == 4


def test_a_delete_wins_over_concurrent_posts(server: ServerProcess) -> None:
    mission, headers = server.create(budget=1000.0)
    deleted_at: list[float] = []
    answered: list[int] = []  # answers before the delete
    late: list[list[int]] = [[] for _ in range(4)]  # per poster, answers to requests sent after it
    errors: list[BaseException] = []
    stop = threading.Event()

    def poster(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            with httpx.Client(base_url=server.url, timeout=60) as client:
                while not stop.is_set():
                    sent = time.monotonic()
                    answer = client.post(url_of(mission), headers=headers, json=random_body(rng))
                    assert answer.status_code in (200, 404), answer.text
                    (late[seed] if deleted_at and sent > deleted_at[0] else answered).append(answer.status_code)
        except BaseException as err:  # an assertion in a thread would otherwise only warn
            errors.append(err)

    def wait_until(done, what: str) -> None:
        deadline = time.monotonic() + 60
        while not done():
            assert time.monotonic() < deadline and not errors, (what, errors)
            time.sleep(0.01)

    threads = [threading.Thread(target=poster, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    try:
        wait_until(lambda: answered.count(200) >= 4, "four readings applied before the delete")
        assert server.client.delete(url_of(mission, ""), headers=headers).status_code == 200
        deleted_at.append(time.monotonic())
        wait_until(lambda: all(late), "every poster answered after the delete")
    finally:  # the posters never outlive the test (the server is the module's)
        stop.set()
        for thread in threads:
            thread.join(timeout=60)
    assert not errors, errors
    assert {code for codes in late for code in codes} == {404}  # nothing after the delete was applied
    assert server.client.get(url_of(mission, ""), headers=headers).status_code == 404


def test_bad_missions_and_readings_are_4xx(server: ServerProcess) -> None:
    base = {"arena": ARENA, "start": [0.0, 0.0], "destination": [1.5, 1.5], "budget": 12.0, "num_nodes": 40}
    for change, field in [({"destination": [0.0, 0.0]}, "destination"),
                          ({"arena": [-1e308, -1e308, 1e308, 1e308], "destination": [1, 1]}, "arena"),
                          ({"arena": [0, 0, 1e-300, 1e-300], "destination": [1e-300, 1e-300], "budget": 1e10},
                           "arena"),
                          ({"budget": 1e10}, "budget"), ({"value_range": [-1e308, 1e308]}, "value_range"),
                          ({"num_nodes": 1500}, "num_nodes")]:  # over --max-num-nodes
        answer = server.client.post("/v1/missions", json={**base, **change})
        assert answer.status_code == 422, (change, answer.text)
        assert answer.json()["detail"][0]["loc"][:2] == ["body", field]
    # The default OffRIPP planner: a huge reading, raw 0-255 readings with the default range
    # [0, 1], 1e10 with a tiny range are refused, and the mission goes on unharmed.
    for value_range, value in (([0.0, 1.0], 1e39), ([0.0, 1.0], 255.0), ([0.0, 1e-9], 1e10)):
        mission, headers = server.create(planner=OFFRIPP_SPEC, value_range=value_range)
        answer = server.client.post(url_of(mission), headers=headers,
                                    json={"position": [0.1, 0.1], "samples": [{"position": [0.1, 0.1], "value": 0.0},
                                                                              {"position": [0.2, 0.1], "value": value}]})
        assert answer.status_code == 422 and answer.json()["detail"][0]["loc"] == ["body", "samples", "1", "value"]
        assert state_of(server, mission, headers)["seq"] == 0  # the mission never saw them
        good = server.client.post(url_of(mission), headers=headers, json={"position": mission["waypoint"]})
        assert good.status_code == 200 and good.json()["seq"] == 1


def test_a_flood_of_readings_is_thinned_and_charged(server: ServerProcess) -> None:
    # 10,000 readings 0.35 m apart (each passes the 0.3 m spacing rule) with travelled 0:
    # at most 200 reach the GP, and the reported path is charged.
    mission, headers = server.create(budget=1500.0)
    xs = 0.1 + 1.3 * (np.arange(10_000) % 2)
    ys = np.linspace(0.0, 1.5, 10_000)
    samples = [{"position": [float(x), float(y)], "value": 0.5} for x, y in zip(xs, ys)]
    answer = server.client.post(url_of(mission), headers=headers,
                                json={"position": [0.1, 1.5], "samples": samples, "travelled": 0})
    assert answer.status_code == 200, answer.text
    data = answer.json()
    # The first reading, 0.1 m from the start, is under the spacing; the other 9,999 pass it.
    assert data["readings_used"] == 200 and data["readings_capped"] == 9_999 - 200
    path = np.hypot(np.diff(xs), np.diff(ys)).sum() + np.hypot(xs[0], ys[0]) + np.hypot(xs[-1] - 0.1, ys[-1] - 1.5)
    assert data["remaining_budget"] == pytest.approx(max(1500.0 - path, 0.0), abs=1e-6)


def test_two_processes_on_one_state_dir(server: ServerProcess) -> None:
    second = subprocess.run([sys.executable, "-m", "offripp.cli", "serve", "--planner", "greedy", "--port", "1",
                             "--state-dir", str(server.state_dir)], cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
    assert second.returncode == 2 and "is in use by another process" in second.stderr
    assert server.client.get("/v1/health").status_code == 200  # the first one is unharmed


def test_kill_9_in_the_middle_of_a_request_then_retry(tmp_path: Path) -> None:
    gate = Gate(tmp_path / "gate")
    first = ServerProcess(tmp_path / "state", [GATED], env=gate.env()).start()
    failed: list[Exception] = []
    try:
        mission, headers = first.create(budget=12.0)
        body = {"position": mission["waypoint"], "samples": [{"position": [0.05, 0.05], "value": 0.6}], "seq": 1}

        def request() -> None:
            try:
                httpx.post(first.url + url_of(mission), headers=headers, json=body, timeout=60)
            except httpx.TransportError as err:
                failed.append(err)

        gate.arm()
        thread = threading.Thread(target=request)
        thread.start()
        gate.wait_entered()  # the decision is running, and stays so until the gate opens
    finally:
        first.kill()
        gate.release()
    thread.join(timeout=60)
    assert failed  # the robot never got its answer
    second = ServerProcess(tmp_path / "state", [GATED], port=first.port, env=gate.env()).start()
    try:
        retry = second.client.post(url_of(mission), headers=headers, json=body)
        assert retry.status_code == 200 and retry.json()["seq"] == 1 and not retry.json()["repeated"]
        again = second.client.post(url_of(mission), headers=headers, json=body).json()
        assert again["repeated"] and again["remaining_budget"] == retry.json()["remaining_budget"]
        status = state_of(second, mission, headers)
        assert status["seq"] == 1 and status["readings"] == 1
        travelled = np.hypot(0.05, 0.05) + np.hypot(*(np.array(mission["waypoint"]) - 0.05))
        assert retry.json()["remaining_budget"] == pytest.approx(12.0 - travelled, abs=1e-9)  # charged once
    finally:
        second.kill()


def test_belief_settings_are_saved_with_the_mission_and_old_logs_replay(tmp_path: Path) -> None:
    state = tmp_path / "state"
    first = ServerProcess(state, ["greedy"], args=("--alpha", "1e-4")).start()
    try:
        mission, headers = first.create(seed=8)
        body = {"position": [0.4, 0.3], "samples": [{"position": [0.2, 0.2], "value": 0.9}]}
        assert first.client.post(url_of(mission), headers=headers, json=body).status_code == 200
        before = state_of(first, mission, headers)
    finally:
        first.kill()
    # A mission logged before settings were saved with missions (no mission_config, no
    # 'updated' column): it replays with the service's alpha, as it did.
    db = sqlite3.connect(state / "missions.sqlite")
    request = json.loads(db.execute("SELECT request FROM missions").fetchone()[0])
    legacy = {k: v for k, v in request.items() if k != "mission_config"}
    db.execute("INSERT INTO missions (id, token_sha256, request, status, created) VALUES (?, ?, ?, 'open', ?)",
               ("legacy", token_digest("legacy-token"), json.dumps(legacy), time.time()))
    db.execute("INSERT INTO events VALUES ('legacy', 1, ?, ?)", (json.dumps(body), "{}"))
    db.commit()
    db.close()
    second = ServerProcess(state, ["greedy"], port=first.port, args=("--alpha", "1e-2")).start()
    try:
        after = state_of(second, mission, headers)
        assert after["cov_trace"] == before["cov_trace"]  # alpha 1e-4, as the mission was started
        old = state_of(second, {"mission_id": "legacy"}, {"Authorization": "Bearer legacy-token"})
        online = OnlinePlanner.from_spec("greedy", seed=8, config=MissionConfig(alpha=1e-2))
        online.start(arena=ARENA, start=[0, 0], destination=[1.5, 1.5], budget=12.0, num_nodes=100, seed=8)
        online.observe(*body["samples"][0].values())
        online.next_waypoint(body["position"])
        assert old["cov_trace"] == online.belief.cov_trace and old["seq"] == 1
    finally:
        second.kill()


def test_limits_expiry_rates_and_the_admin_token(tmp_path: Path) -> None:
    admin = "a-very-secret-admin-token"
    # missions expire after an hour idle; the test ages them in the log instead of waiting
    args = ("--max-open-missions", "2", "--mission-expiry", "3600", "--mission-rate", "2", "--mission-burst", "4",
            "--max-requests-per-mission", "2", "--max-readings-per-request", "5")
    server = ServerProcess(tmp_path / "state", ["greedy"], args=args, env={"OFFRIPP_SERVE_ADMIN_TOKEN": admin})
    # start() polls /v1/health, which still answers liveness without the token
    server.start()
    try:
        assert server.client.get("/v1/health").json() == {"status": "ok", "version": server.client.get(
            "/v1/health").json()["version"]}  # no planners, no mission count
        boss = {"Authorization": f"Bearer {admin}"}
        assert server.client.get("/v1/health", headers=boss).json()["planners"] == ["greedy"]
        body = {"arena": ARENA, "start": [0, 0], "destination": [1.5, 1.5], "budget": 12.0, "num_nodes": 40}
        assert server.client.post("/v1/missions", json=body).status_code == 401
        one, one_headers = server.create(headers=boss)
        two, two_headers = server.create(headers=boss)
        full = server.client.post("/v1/missions", json=body, headers=boss)
        assert full.status_code == 429 and "Retry-After" in full.headers
        # At most 5 readings per request reach the GP; the rest are reported, not used.
        samples = [{"position": [0.1 + 1.3 * (i % 2), 0.02 * i], "value": 0.5} for i in range(50)]  # zigzag
        answer = server.client.post(url_of(one), headers=one_headers,
                                    json={"position": [1.4, 0.1], "samples": samples, "travelled": 1.4}).json()
        assert answer["readings_used"] == 5 and answer["warnings"]
        assert server.client.post(url_of(one), headers=one_headers, json={"position": [1.4, 0.1]}).status_code == 200
        over = server.client.post(url_of(one), headers=one_headers, json={"position": [1.4, 0.1]})
        assert over.status_code == 409 and "limit" in over.json()["detail"][0]["msg"]  # 2 requests per mission
        # The rate: a burst of 4 per mission, then 2 per second. Polled until the first
        # refusal: 40 polls outrun 2 tokens a second on any machine that answers a poll in
        # under 0.4 s; the first 3 are within the burst whatever the machine's speed.
        codes = []
        while len(codes) < 40 and 429 not in codes:
            codes.append(server.client.get(url_of(two, ""), headers=two_headers).status_code)
        assert codes[:3] == [200] * 3 and codes[-1] == 429 and set(codes[:-1]) == {200}
        with contextlib.closing(sqlite3.connect(server.state_dir / "missions.sqlite")) as db, db:
            db.execute("UPDATE missions SET updated = COALESCE(updated, created) - 7200")  # both idle for two hours
        time.sleep(1.0)  # at least one rate token back (2 per second), so the next request is not a 429
        expired = server.client.post(url_of(two), headers=two_headers, json={"position": [0.1, 0.1]})
        assert expired.status_code == 409 and "expired" in expired.json()["detail"][0]["msg"]
        assert server.create(headers=boss)[0]["mission_id"]  # expired missions no longer count as open
    finally:
        server.kill()


def test_one_client_address_may_have_only_so_many_requests_in_flight(tmp_path: Path) -> None:
    server = ServerProcess(tmp_path / "state", [SLOW_RAOR], args=("--max-inflight-per-client", "2")).start()
    try:
        missions = [server.create(budget=12.0) for _ in range(2)]  # two missions: no per-mission queue limit hit
        answers: list[httpx.Response] = []

        def slow_post(mission: dict, headers: dict) -> None:
            # A poll being answered holds a slot too, so a decision arriving just then is the one
            # refused; it tries again, as a client honouring Retry-After would (sooner, to stay
            # within the other decision's seconds).
            body = {"position": mission["waypoint"], "samples": [{"position": [0.05, 0.05], "value": 0.6}]}
            for _ in range(100):
                answer = httpx.post(server.url + url_of(mission), headers=headers, json=body, timeout=120)
                if answer.status_code != 429:
                    break
                time.sleep(0.05)
            answers.append(answer)

        threads = [threading.Thread(target=slow_post, args=pair) for pair in missions]
        for thread in threads:
            thread.start()
        time.sleep(0.3)  # usually both decisions reach the server before the first poll (else the retry)
        refused = None
        deadline = time.monotonic() + 60
        while refused is None and time.monotonic() < deadline and any(t.is_alive() for t in threads):
            answer = server.client.get("/v1/health")  # the same address: the third request in flight
            if answer.status_code == 429:
                refused = answer
            time.sleep(0.05)
        for thread in threads:
            thread.join(timeout=120)
        assert refused is not None, "no request was refused while two slow decisions were in flight"
        assert refused.headers["Retry-After"] == "1"
        # refused because two were in flight (a limit that admitted one would refuse at 1)
        assert refused.json()["detail"][0]["loc"] == ["request", "client"]
        assert refused.json()["detail"][0]["msg"].startswith("2 requests from this address are in flight")
        assert [a.status_code for a in answers] == [200, 200]  # the two in flight were served
        assert server.client.get("/v1/health").status_code == 200  # and the count went back down
    finally:
        server.kill()
    with pytest.raises(ConfigError, match="max_inflight_per_client"):
        ServiceConfig(planners=("greedy",), max_inflight_per_client=-1).validate()


def test_a_failure_between_deciding_and_logging_leaves_the_mission_as_it_was(tmp_path: Path,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    # In process, to inject the faults: the log write fails once, then the planner does.
    service = PlanningService(ServiceConfig(state_dir=str(tmp_path)))
    body = {"arena": ARENA, "start": [0.0, 0.0], "destination": [1.5, 1.5], "budget": 12.0, "num_nodes": 60, "seed": 4}
    try:
        mission, twin = (service.create(MissionRequest(**body)) for _ in range(2))
        request = MeasurementsRequest(position=[0.4, 0.3], samples=[{"position": [0.6, 0.2], "value": 0.9}])
        append = service.store.append

        def broken_append(*args, **kwargs):
            raise sqlite3.OperationalError("disk I/O error")

        monkeypatch.setattr(service.store, "append", broken_append)
        with pytest.raises(sqlite3.OperationalError):
            service.measure(mission["mission_id"], mission["token"], request)
        monkeypatch.setattr(service.store, "append", append)
        online = service._load(mission["mission_id"], service.store.mission(mission["mission_id"])).online
        act = online.planner.act

        def broken_act(obs):
            online.planner.act = act
            raise RuntimeError("planner crashed")

        online.planner.act = broken_act
        with pytest.raises(RuntimeError):
            service.measure(mission["mission_id"], mission["token"], request)
        answers = [service.measure(m["mission_id"], m["token"], request) for m in (mission, twin)]
        untimed = [{k: v for k, v in a.items() if not k.endswith("_ms")} for a in answers]
        assert untimed[0] == untimed[1]  # as if the failed requests never came
        assert answers[0]["seq"] == 1 and answers[0]["readings_used"] == 1
        states = [service.status(m["mission_id"], m["token"]) for m in (mission, twin)]
        for key in ("cov_trace", "remaining_budget", "path", "readings", "seq"):
            assert states[0][key] == states[1][key], key
    finally:
        service.close()


def test_serve_help_shows_the_service_defaults() -> None:
    defaults = ServiceConfig()
    for flag, name, kind, default, _ in SERVE_LIMITS:
        assert getattr(defaults, name) == default and isinstance(default, kind), flag
