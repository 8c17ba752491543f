"""Property-based fuzz of ``offripp serve``'s OpenAPI schema on a real server: bodies built
from the schema's own request fields, each field valid, mistyped, non-finite, out of range
or missing, plus unknown fields, mission ids and tokens. No answer may be a 5xx."""

from __future__ import annotations

import json
import math

import pytest

from _helpers import require_module

hypothesis = require_module("hypothesis")
require_module("fastapi")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from _serve_helpers import ServerProcess  # noqa: E402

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
