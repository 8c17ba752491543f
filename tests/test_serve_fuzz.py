"""Property-based fuzz of ``offripp serve``'s OpenAPI schema on a real server: bodies built
from the schema's own request fields, each field valid, mistyped, non-finite, out of range
or missing, plus unknown fields, mission ids and tokens; and missions on every shipped
planner with arbitrary arenas, value ranges and sample counts. No answer may be a 5xx."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from _helpers import require_module

hypothesis = require_module("hypothesis")
require_module("fastapi")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from _serve_helpers import OFFRIPP_SPEC, ROOT, ServerProcess  # noqa: E402

EXAMPLES = 60  # per test; the whole file stays under a minute on one core
TOKEN_CHARS = st.characters(min_codepoint=33, max_codepoint=126)  # what an HTTP header can carry


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    process = ServerProcess(tmp_path_factory.mktemp("fuzz") / "state", ["greedy"]).start()
    process.schema = process.client.get("/openapi.json").json()
    process.mission, process.headers = process.create(num_nodes=40)
    yield process
    process.kill()


def request_fields(schema: dict, path: str) -> list[str]:
    body = schema["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
    name = body["$ref"].rsplit("/", 1)[1]
    return list(schema["components"]["schemas"][name]["properties"])


numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
                    st.floats(-2.0, 3.0))
junk = st.one_of(st.none(), st.booleans(), st.text(max_size=20), numbers,
                 st.lists(numbers, max_size=6), st.dictionaries(st.text(max_size=5), numbers, max_size=3))
point = st.lists(st.floats(-0.5, 2.0), min_size=2, max_size=2)
plausible = {
    "arena": st.just([0.0, 0.0, 1.5, 1.5]), "start": point, "destination": point, "position": point,
    "budget": st.floats(-1.0, 30.0), "planner": st.sampled_from(["greedy", "raor", "x.y:Z", "catnipp:/etc/passwd"]),
    "num_nodes": st.integers(-5, 3000), "seed": st.integers(-3, 2**32), "value_range": st.lists(numbers, max_size=3),
    "samples": st.lists(st.fixed_dictionaries({"position": point, "value": numbers}), max_size=5),
    "travelled": st.floats(-1.0, 20.0),
}


def bodies(fields: list[str]) -> st.SearchStrategy[dict]:
    """A dict over the schema's fields: each present (plausible or junk) or absent, plus
    sometimes an unknown field."""
    parts = {name: st.one_of(st.none().map(lambda _: KeyError), plausible.get(name, junk), junk) for name in fields}
    extra = st.dictionaries(st.sampled_from(["colour", "__proto__", "id"]), junk, max_size=1)
    return st.tuples(st.fixed_dictionaries(parts), extra).map(
        lambda pair: {**{k: v for k, v in pair[0].items() if v is not KeyError}, **pair[1]})


def post(server: ServerProcess, url: str, body: dict, headers: dict | None = None):
    # allow_nan: NaN and Infinity literals are what a sloppy client sends.
    content = json.dumps(body, allow_nan=True)
    return server.client.post(url, content=content, headers={"content-type": "application/json", **(headers or {})})


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])
@given(data=st.data())
def test_mission_creation_never_answers_5xx(server: ServerProcess, data: st.DataObject) -> None:
    body = data.draw(bodies(request_fields(server.schema, "/v1/missions")))
    if isinstance(body.get("num_nodes"), int) and body["num_nodes"] > 300:
        body["num_nodes"] = 300  # valid but slow roadmaps add nothing to the fuzz
    answer = post(server, "/v1/missions", body)
    assert answer.status_code < 500, (body, answer.text)
    assert answer.status_code in (201, 413, 422), answer.text


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])
@given(data=st.data())
def test_measurements_never_answer_5xx(server: ServerProcess, data: st.DataObject) -> None:
    path = "/v1/missions/{mission_id}/measurements"
    body = data.draw(bodies(request_fields(server.schema, path)))
    mission_id = data.draw(st.one_of(st.just(server.mission["mission_id"]), st.text("abcdef0123456789", max_size=16)))
    headers = data.draw(st.one_of(st.just(server.headers), st.just({}),
                                  st.text(TOKEN_CHARS, max_size=10).map(lambda t: {"Authorization": "Bearer x" + t})))
    answer = post(server, path.format(mission_id=mission_id or "0"), body, headers)
    assert answer.status_code < 500, (body, answer.text)
    if answer.status_code == 200:
        assert all(math.isfinite(v) for v in answer.json()["waypoint"])


@settings(max_examples=EXAMPLES // 2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(method=st.sampled_from(["GET", "DELETE"]), suffix=st.sampled_from(["", "/belief.png"]),
       mission_id=st.text(st.characters(min_codepoint=32, exclude_characters="/?#%\x7f"), min_size=1, max_size=20),
       token=st.text(TOKEN_CHARS, max_size=12))
def test_reads_and_deletes_never_answer_5xx(server: ServerProcess, method: str, suffix: str, mission_id: str,
                                            token: str) -> None:
    headers = {"Authorization": f"Bearer x{token}"}
    answer = server.client.request(method, f"/v1/missions/{mission_id}{suffix}", headers=headers)
    assert answer.status_code < 500, answer.text


# ----------------------------------------------------------------------------- every planner
def shipped_planners() -> list[str]:
    """greedy, RAOr and every shipped light policy: the CAtNIPP behaviour policies, the
    OffRIPP, BC and offline PPO runs (the deploy commands' default OffRIPP model among them)."""
    root = ROOT / "models"

    def light_runs(algo: str) -> list[Path]:
        # the service plans the light task: the fruit3d runs (Table II) are not its planners
        return [run for run in sorted((root / algo).iterdir()) if (run / "model.pt").is_file()
                and json.loads((run / "config.json").read_text()).get("task", "light") == "light"]

    specs = ["greedy", "raor:iterations=20"]
    specs += [f"catnipp:models/light/{name}.pt" for name in ("catnipp-expert", "catnipp-medium")]
    specs += [f"offripp:models/offripp/{run.name}" for run in light_runs("offripp")]
    for run in light_runs("bc"):  # a BC run trained with waypoint targets plays as waypoint:, also on onnxruntime
        if json.loads((run / "config.json").read_text()).get("waypoint_steps"):
            specs += [f"waypoint:models/bc/{run.name}", f"waypoint:models/bc/{run.name}/model.onnx"]
        else:
            specs.append(f"bc:models/bc/{run.name}")
    specs += [f"catnipp:models/ppo-offline/{run.name}/model.pt" for run in light_runs("ppo-offline")]
    return specs


@pytest.fixture(scope="module")
def every_planner(tmp_path_factory: pytest.TempPathFactory):
    specs = shipped_planners()
    assert OFFRIPP_SPEC in specs and len(specs) >= 12
    process = ServerProcess(tmp_path_factory.mktemp("fuzz-planners") / "state", specs,
                            # clip: out-of-range readings reach the planners instead of a 422
                            args=("--create-burst", "1000", "--mission-burst", "1000", "--value-policy", "clip")).start()
    process.specs = specs
    yield process
    process.kill()


finite = st.floats(allow_nan=False, allow_infinity=False)
absurd = st.sampled_from([1e-300, 1e-9, 1e9, 1e300, 1e308])


@st.composite
def missions(draw, specs: list[str]) -> dict:
    """A mission: any planner, a square arena of any origin and side, any value range, start
    and destination inside; in about half of them one of these is odd (absurd scales,
    huge origins, a point outside, a budget far too large)."""
    odd = draw(st.sampled_from([None] * 5 + ["side", "origin", "range", "budget", "corner"]))
    side = draw(absurd if odd == "side" else st.floats(1e-2, 1e2))
    origin = finite if odd == "origin" else st.floats(-1e2, 1e2)
    xmin, ymin = draw(origin), draw(origin)
    arena = [xmin, ymin, xmin + side, ymin + side]
    corner = st.tuples(st.floats(-0.1, 1.1) if odd == "corner" else st.floats(0.0, 1.0), st.floats(0.0, 1.0))
    start, destination = draw(corner), draw(corner)
    low = draw(finite if odd == "range" else st.floats(-1e3, 1e3))
    width = draw(absurd if odd == "range" else st.floats(1e-3, 1e4))
    return {"arena": arena, "planner": draw(st.sampled_from(specs)),
            "start": [xmin + start[0] * side, ymin + start[1] * side],
            "destination": [xmin + destination[0] * side, ymin + destination[1] * side],
            "budget": draw(absurd if odd == "budget" else st.floats(1.5, 20.0).map(lambda b: b * side)),
            "num_nodes": draw(st.integers(18, 60)), "seed": draw(st.integers(0, 100)),
            "value_range": [low, low + width]}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(data=st.data())
def test_every_planner_never_answers_5xx_and_keeps_waypoints_in_the_arena(every_planner: ServerProcess,
                                                                         data: st.DataObject) -> None:
    server = every_planner
    body = data.draw(missions(server.specs))
    created = post(server, "/v1/missions", body)
    assert created.status_code in (201, 422), (body, created.text)
    hypothesis.event(f"mission {created.status_code}")
    if created.status_code != 201:
        return
    mission = created.json()
    xmin, ymin, xmax, ymax = body["arena"]
    low, high = body["value_range"]
    headers = {"Authorization": f"Bearer {mission['token']}"}
    waypoint = mission["waypoint"]
    for _ in range(data.draw(st.integers(1, 3))):
        assert xmin <= waypoint[0] <= xmax and ymin <= waypoint[1] <= ymax, (body, waypoint)
        count = data.draw(st.integers(0, 30))
        fractions = st.one_of(st.floats(0.0, 1.0), st.floats(-2.0, 3.0), st.sampled_from([1e39, -1e39, 1e10]))
        samples = [{"position": [xmin + data.draw(st.floats(0, 1)) * (xmax - xmin),
                                 ymin + data.draw(st.floats(0, 1)) * (ymax - ymin)],
                    "value": low + data.draw(fractions) * (high - low)} for _ in range(count)]
        answer = post(server, f"/v1/missions/{mission['mission_id']}/measurements",
                      {"position": waypoint, "samples": samples}, headers)
        assert answer.status_code in (200, 409, 422), (body, samples, answer.text)
        hypothesis.event(f"measurements {answer.status_code}")
        if answer.status_code != 200:
            continue
        result = answer.json()
        assert all(math.isfinite(v) for v in (*result["waypoint"], result["cov_trace"], result["remaining_budget"]))
        waypoint = result["waypoint"]
        if result["done"]:
            break
    assert xmin <= waypoint[0] <= xmax and ymin <= waypoint[1] <= ymax, (body, waypoint)
