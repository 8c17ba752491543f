"""``offripp serve``: online planning missions over HTTP (FastAPI + uvicorn).

Contract (the OpenAPI document is served at ``/openapi.json``; docs/deploy.md has examples):

* ``POST /v1/missions`` ``{arena, start, destination, budget, planner?, num_nodes?, seed?,
  value_range?}`` -> ``201 {mission_id, token, waypoint, remaining_budget, done}``.
* ``POST /v1/missions/{id}/measurements`` ``{position, samples: [{position, value}, ...],
  travelled?}`` -> ``200 {waypoint, remaining_budget, done, cov_trace, decision_ms, ...}``.
* ``GET /v1/missions`` (the caller's own missions), ``GET /v1/missions/{id}`` (status and
  path), ``GET /v1/missions/{id}/belief.png`` (picture) and ``belief.json`` (GP mean and std
  on the 30 x 30 grid, metres and reading units), ``DELETE /v1/missions/{id}``,
  ``GET /v1/health``.

Every mission call needs ``Authorization: Bearer TOKEN`` with the token its creation
returned (401 without one; another mission's token gets 404, as an unknown mission does).
Bad input gets a 4xx whose ``detail`` names the field (``loc``) and never touches any
mission: 422 for malformed JSON, missing or mistyped fields, NaN/infinite numbers,
positions outside the arena, a non-positive budget or a planner the service was not
started with (the service never imports a module or opens a path a client names), 409 for
a mission that is done or whose budget is spent, 413 for a body over the size limit.

Concurrency: requests run in threads; each mission has its own lock (its requests are
answered in order) and at most ``workers`` decisions run at once, so one mission's slow
RAOr decision does not hold up the others beyond the machine's cores.

Persistence: :class:`~offripp.deploy.store.MissionStore` under ``state_dir``. Open missions
are rebuilt after a restart (also after SIGKILL) by replaying their log on first access;
the replayed mission is in exactly the state the killed service had, the network
planners' LSTM state included, so the next waypoint is the one it would have answered.
"""

from __future__ import annotations

import io
import json
import secrets
import sys
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field

from offripp import __version__
from offripp.config import ConfigBase, ConfigError
from offripp.deploy.arena import DeployError
from offripp.deploy.online import Decision, MissionConfig, OnlinePlanner
from offripp.deploy.store import MissionStore, token_digest

MAX_NODES = 2000
MAX_SAMPLES = 10_000
_SEED_LIMIT = 2**31 - 2


@dataclass
class ServiceConfig(ConfigBase):
    """``offripp serve`` settings."""

    planners: tuple[str, ...] = ("greedy",)
    state_dir: str = "runs/serve"
    alpha: float = 1e-4  # GP reading noise variance (normalised units) of every mission
    workers: int = 4  # decisions computed at once
    max_body_bytes: int = 2_000_000
    cached_missions: int = 64  # missions kept in memory; others are replayed from the log when used
    default_num_nodes: int = 400

    def validate(self) -> None:
        if not self.planners:
            raise ConfigError("ServiceConfig.planners: give at least one planner spec")
        if self.workers < 1 or self.max_body_bytes < 1024 or self.cached_missions < 1:
            raise ConfigError("ServiceConfig: workers >= 1, max_body_bytes >= 1024, cached_missions >= 1")


# ----------------------------------------------------------------------------- schema
Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = Annotated[list[Finite], Field(min_length=2, max_length=2, description="[x, y] metres")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class MissionRequest(_Strict):
    arena: Annotated[list[Finite], Field(min_length=4, max_length=4, description="[xmin, ymin, xmax, ymax] metres, square")]
    start: Point
    destination: Point
    budget: Annotated[float, Field(gt=0, allow_inf_nan=False, description="path length allowed, metres")]
    planner: Annotated[str | None, Field(max_length=512, description="one of the service's planners (GET /v1/health)")] = None
    num_nodes: Annotated[int | None, Field(ge=18, le=MAX_NODES, description="roadmap points")] = None
    seed: Annotated[int | None, Field(ge=0, le=_SEED_LIMIT, description="roadmap seed")] = None
    value_range: Annotated[list[Finite] | None, Field(min_length=2, max_length=2,
                                                       description="[lo, hi] of the raw readings")] = None


class Sample(_Strict):
    position: Point
    value: Finite


class MeasurementsRequest(_Strict):
    position: Point
    samples: Annotated[list[Sample], Field(max_length=MAX_SAMPLES)] = []
    travelled: Annotated[float | None, Field(ge=0, allow_inf_nan=False,
                                             description="odometer metres since the last decision")] = None


class MissionCreated(BaseModel):
    mission_id: str
    token: str
    waypoint: list[float]
    remaining_budget: float
    done: bool


class DecisionAnswer(BaseModel):
    waypoint: list[float]
    remaining_budget: float
    done: bool
    cov_trace: float
    decision_ms: float
    destination_reachable: bool
    node: int
    belief_ms: float
    planner_ms: float


class MissionStatus(BaseModel):
    mission_id: str
    status: str
    planner: str
    request: dict[str, Any]
    remaining_budget: float
    done: bool
    cov_trace: float
    decisions: int
    readings: int
    path: list[list[float]]
    waypoints: list[list[float]]


# ----------------------------------------------------------------------------- errors
class ServiceError(Exception):
    """An answer other than 2xx, with the field it concerns."""

    def __init__(self, status: int, field_name: str, message: str) -> None:
        super().__init__(message)
        self.status, self.field_name, self.message = status, field_name, message


def _detail(loc: list[Any], message: str, kind: str) -> dict[str, Any]:
    return {"detail": [{"loc": loc, "msg": message, "type": kind}]}


def _deploy_field(err: DeployError) -> str:
    return str(err).split(":", 1)[0].split(".", 1)[0]


def _json_problem(body: bytes) -> str | None:
    """Why ``body`` is not strict JSON (NaN and Infinity are not JSON numbers), or None."""
    def refuse(constant: str) -> None:
        raise ValueError(f"{constant} is not a JSON number; send finite numbers")

    try:
        json.loads(body, parse_constant=refuse)
    except ValueError as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        return str(err)
    return None


# ----------------------------------------------------------------------------- missions
@dataclass
class _Mission:
    mission_id: str
    request: dict[str, Any]
    online: OnlinePlanner
    status: str
    seq: int = 0
    waypoints: list[tuple[float, float]] = field(default_factory=list)
    last: Decision | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


def _apply(online: OnlinePlanner, body: dict[str, Any]) -> Decision:
    """One measurements request on a mission (live and in replay alike)."""
    for sample in body.get("samples", []):
        online.observe(sample["position"], sample["value"])
    return online.next_waypoint(body["position"], travelled=body.get("travelled"))


class PlanningService:
    """Missions, their planners and their log (the app's state)."""

    def __init__(self, config: ServiceConfig) -> None:
        config.validate()
        self.config = config
        self.store = MissionStore(config.state_dir)
        self.mission_config = MissionConfig(alpha=config.alpha)
        self._missions: OrderedDict[str, _Mission] = OrderedDict()
        self._missions_lock = threading.Lock()
        self._deciding = threading.BoundedSemaphore(config.workers)
        for spec in config.planners:  # fail at start-up, not at the first mission
            OnlinePlanner.from_spec(spec, config=self.mission_config)
        if "torch" in sys.modules:
            import torch

            torch.set_num_threads(1)  # one core per decision; concurrent missions use the others

    # -------------------------------------------------------------- helpers
    def _start(self, request: dict[str, Any]) -> tuple[OnlinePlanner, Decision]:
        online = OnlinePlanner.from_spec(request["planner"], seed=request["seed"], config=self.mission_config)
        decision = online.start(arena=request["arena"], start=request["start"], destination=request["destination"],
                                budget=request["budget"], num_nodes=request["num_nodes"], seed=request["seed"],
                                value_range=request["value_range"])
        return online, decision

    def _cache(self, mission: _Mission) -> None:
        with self._missions_lock:
            self._missions[mission.mission_id] = mission
            self._missions.move_to_end(mission.mission_id)
            while len(self._missions) > self.config.cached_missions:
                self._missions.popitem(last=False)  # replayed from the log when used again

    def mission(self, mission_id: str, token: str) -> _Mission:
        """The caller's mission (replayed from the log if not in memory); 404 otherwise."""
        row = self.store.mission(mission_id)
        if row is None or row["status"] == "deleted" or not secrets.compare_digest(row["token_sha256"],
                                                                                  token_digest(token)):
            raise ServiceError(404, "mission_id", f"no mission {mission_id!r} for this token")
        with self._missions_lock:
            mission = self._missions.get(mission_id)
        if mission is None:
            mission = self._replay(mission_id, row)
        return mission

    def _replay(self, mission_id: str, row: dict[str, Any]) -> _Mission:
        online, decision = self._start(row["request"])
        mission = _Mission(mission_id, row["request"], online, row["status"], waypoints=[decision.waypoint],
                           last=decision)
        for body in self.store.events(mission_id):
            mission.last = _apply(online, body)
            mission.waypoints.append(mission.last.waypoint)
            mission.seq += 1
        self._cache(mission)
        return mission

    # -------------------------------------------------------------- endpoints
    def create(self, body: MissionRequest) -> dict[str, Any]:
        planner = body.planner or self.config.planners[0]
        if planner not in self.config.planners:
            raise ServiceError(422, "planner", f"planner {planner!r} is not served here; choose one of "
                                               f"{list(self.config.planners)}")
        request = body.model_dump()
        request.update(planner=planner, num_nodes=body.num_nodes or self.config.default_num_nodes,
                       seed=body.seed if body.seed is not None else secrets.randbelow(_SEED_LIMIT),
                       value_range=body.value_range or [0.0, 1.0])
        with self._deciding:
            online, decision = self._start(request)
        mission_id, token = secrets.token_hex(8), secrets.token_urlsafe(24)
        status = "done" if decision.done else "open"
        self.store.create(mission_id, token, request, status)
        self._cache(_Mission(mission_id, request, online, status, waypoints=[decision.waypoint], last=decision))
        return {"mission_id": mission_id, "token": token, "waypoint": list(decision.waypoint),
                "remaining_budget": decision.remaining_budget, "done": decision.done}

    def measure(self, mission_id: str, token: str, body: MeasurementsRequest) -> dict[str, Any]:
        mission = self.mission(mission_id, token)
        with mission.lock:
            online = mission.online
            if mission.status != "open" or (mission.last is not None and mission.last.done):
                raise ServiceError(409, "mission_id", f"mission {mission_id} is {mission.status}; start a new one")
            if online.remaining_budget <= 0:
                raise ServiceError(409, "budget", "the mission's budget is already spent")
            payload = body.model_dump()
            # Validate everything before the mission sees any of it: a refused request
            # leaves the mission exactly as it was.
            for i, sample in enumerate(payload["samples"]):
                try:
                    online.arena.check(sample["position"], "position")
                except DeployError as err:
                    raise ServiceError(422, f"samples.{i}.position", str(err)) from None
            online.arena.check(payload["position"], "position")
            with self._deciding:
                decision = _apply(online, payload)
            mission.seq += 1
            mission.last = decision
            mission.waypoints.append(decision.waypoint)
            mission.status = "done" if decision.done else "open"
            self.store.append(mission_id, mission.seq, payload, decision.to_dict(), mission.status)
        return {"waypoint": list(decision.waypoint), "remaining_budget": decision.remaining_budget,
                "done": decision.done, "cov_trace": decision.cov_trace, "decision_ms": decision.decision_ms,
                "destination_reachable": decision.destination_reachable, "node": decision.node,
                "belief_ms": decision.belief_ms, "planner_ms": decision.planner_ms}

    def status(self, mission_id: str, token: str) -> dict[str, Any]:
        mission = self.mission(mission_id, token)
        with mission.lock:
            online = mission.online
            return {"mission_id": mission_id, "status": mission.status, "planner": mission.request["planner"],
                    "request": mission.request, "remaining_budget": online.remaining_budget,
                    "done": bool(mission.last and mission.last.done), "cov_trace": float(online.belief.cov_trace),
                    "decisions": len(online.decisions), "readings": online.readings_received,
                    "path": [list(p) for p in online.reported_path], "waypoints": [list(w) for w in mission.waypoints]}

    def belief_png(self, mission_id: str, token: str) -> bytes:
        mission = self.mission(mission_id, token)
        with mission.lock:
            return render_belief(mission.online, mission.waypoints[-1])

    def belief(self, mission_id: str, token: str) -> dict[str, Any]:
        mission = self.mission(mission_id, token)
        with mission.lock:
            online = mission.online
            low, high = online.value_range
            return {"grid": online.arena.to_metres(online.belief.grid).tolist(),
                    "mean": (online.belief.grid_mean * (high - low) + low).tolist(),
                    "std": (np.sqrt(online.belief.grid_var) * (high - low)).tolist(),
                    "cov_trace": float(online.belief.cov_trace)}

    def delete(self, mission_id: str, token: str) -> dict[str, Any]:
        mission = self.mission(mission_id, token)
        with mission.lock:
            mission.status = "deleted"
            self.store.set_status(mission_id, "deleted")
        with self._missions_lock:
            self._missions.pop(mission_id, None)
        return {"mission_id": mission_id, "status": "deleted"}


def render_belief(online: OnlinePlanner, waypoint: tuple[float, float]) -> bytes:
    """PNG of the GP mean and std over the arena with the reported path and the waypoint."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    belief, arena = online.belief, online.arena
    size = int(round(np.sqrt(len(belief.grid_mean))))
    extent = (arena.xmin, arena.xmax, arena.ymin, arena.ymax)
    path = np.asarray(online.reported_path)
    figure = Figure(figsize=(8, 3.8), dpi=80)
    FigureCanvasAgg(figure)
    for axis, values, title in zip(figure.subplots(1, 2), (belief.grid_mean, np.sqrt(belief.grid_var)),
                                   ("GP mean (normalised)", "GP std")):
        # The grid is x-major (index = size * i + j, x_i, y_j): transpose for imshow's rows = y.
        image = axis.imshow(values.reshape(size, size).T, origin="lower", extent=extent, cmap="viridis")
        figure.colorbar(image, ax=axis, fraction=0.046)
        axis.plot(path[:, 0], path[:, 1], "w-", lw=1.5)
        axis.plot(*waypoint, "r*", ms=12)
        axis.set_title(title)
        axis.set_xlabel("x (m)")
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


# ----------------------------------------------------------------------------- the app
class BodyLimit:
    """ASGI middleware: 413 for a request body over ``limit`` bytes, by its
    Content-Length or, for a chunked body, by reading it (then replayed to the app). Plain
    ASGI rather than an ``@app.middleware`` function, which wraps every request in an
    extra task and stream."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app, self.limit = app, limit

    async def _refuse(self, send: Any) -> None:
        body = json.dumps(_detail(["body"], f"request body over {self.limit} bytes", "too_large")).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None:
            if not length.isdigit() or int(length) > self.limit:
                return await self._refuse(send)
            return await self.app(scope, receive, send)
        if scope["method"] not in ("POST", "PUT", "PATCH"):
            return await self.app(scope, receive, send)
        chunks, size, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            more = message.get("more_body", False)
            if size > self.limit:
                return await self._refuse(send)
        replayed = False

        async def replay() -> dict[str, Any]:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


def create_app(config: ServiceConfig) -> FastAPI:
    """The FastAPI application of ``offripp serve``."""
    service = PlanningService(config)
    app = FastAPI(title="offripp planning service", version=__version__,
                  description="Online informative path planning for robots (offripp.deploy).")
    app.state.service = service
    bearer = HTTPBearer(auto_error=False)

    # async: a plain function dependency would be run in the thread pool, one more thread
    # hop per request (about a millisecond on a busy core) for a string comparison.
    async def token(credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> str:
        if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
            raise ServiceError(401, "Authorization", "send the mission's token as 'Authorization: Bearer TOKEN'")
        return credentials.credentials

    @app.exception_handler(ServiceError)
    def _service_error(request: Request, err: ServiceError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if err.status == 401 else None
        return JSONResponse(_detail(["body" if "." in err.field_name or err.status == 422 else "path",
                                     *err.field_name.split(".")], err.message, "offripp"),
                            status_code=err.status, headers=headers)

    @app.exception_handler(DeployError)
    def _deploy_error(request: Request, err: DeployError) -> JSONResponse:
        return JSONResponse(_detail(["body", _deploy_field(err)], str(err), "value_error"), status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, err: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the input back, and a NaN there cannot be encoded as
        # JSON (a 500); answer with the location and message only.
        errors = [{"loc": [str(part) for part in e.get("loc", ())], "msg": str(e.get("msg", "")),
                   "type": str(e.get("type", ""))} for e in err.errors()]
        if any(e["loc"] == ["body"] or e["type"] == "json_invalid" for e in errors):
            problem = _json_problem(await request.body())
            if problem:
                errors = [{"loc": ["body"], "msg": f"body: not valid JSON ({problem})", "type": "json_invalid"}]
        return JSONResponse({"detail": errors}, status_code=422)

    app.add_middleware(BodyLimit, limit=config.max_body_bytes)

    @app.get("/v1/health")
    def health() -> dict[str, Any]:
        return {"status": "ok", "version": __version__, "planners": list(config.planners),
                "open_missions": service.store.count_open()}

    @app.post("/v1/missions", status_code=201, response_model=MissionCreated)
    def create_mission(body: MissionRequest) -> dict[str, Any]:
        return service.create(body)

    @app.get("/v1/missions")
    def my_missions(auth: str = Depends(token)) -> dict[str, Any]:
        return {"missions": service.store.owned(auth)}

    @app.post("/v1/missions/{mission_id}/measurements", response_model=DecisionAnswer)
    def measurements(mission_id: str, body: MeasurementsRequest, auth: str = Depends(token)) -> dict[str, Any]:
        return service.measure(mission_id, auth, body)

    @app.get("/v1/missions/{mission_id}", response_model=MissionStatus)
    def mission_status(mission_id: str, auth: str = Depends(token)) -> dict[str, Any]:
        return service.status(mission_id, auth)

    @app.get("/v1/missions/{mission_id}/belief.png", response_class=Response,
             responses={200: {"content": {"image/png": {}}}})
    def belief_png(mission_id: str, auth: str = Depends(token)) -> Response:
        return Response(service.belief_png(mission_id, auth), media_type="image/png")

    @app.get("/v1/missions/{mission_id}/belief.json")
    def belief_json(mission_id: str, auth: str = Depends(token)) -> dict[str, Any]:
        """The GP belief on the 30 x 30 evaluation grid in metres: mean and std in reading units."""
        return service.belief(mission_id, auth)

    @app.delete("/v1/missions/{mission_id}")
    def end_mission(mission_id: str, auth: str = Depends(token)) -> dict[str, Any]:
        return service.delete(mission_id, auth)

    return app


def run_service(config: ServiceConfig, host: str = "127.0.0.1", port: int = 8080) -> None:
    """Serve until interrupted (``offripp serve``)."""
    import uvicorn

    app = create_app(config)
    print(f"offripp serve: http://{host}:{port} (planners: {', '.join(config.planners)}; "
          f"state: {config.state_dir})", flush=True)
    uvicorn.run(app, host=host, port=port, log_level="warning", access_log=False)


__all__ = ["MissionRequest", "MeasurementsRequest", "PlanningService", "ServiceConfig", "create_app",
           "render_belief", "run_service"]
