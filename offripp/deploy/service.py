"""``offripp serve``: online planning missions over HTTP (FastAPI + uvicorn).

Contract (the OpenAPI document is served at ``/openapi.json``; docs/deploy.md has examples):

* ``POST /v1/missions`` ``{arena, start, destination, budget, planner?, num_nodes?, seed?,
  value_range?}`` -> ``201 {mission_id, token, waypoint, remaining_budget, done}``.
* ``POST /v1/missions/{id}/measurements`` ``{position, samples: [{position, value}, ...],
  travelled?, seq?}`` -> ``200 {waypoint, remaining_budget, done, cov_trace, decision_ms,
  seq, warnings, ...}``.
* ``GET /v1/missions`` (the caller's own missions), ``GET /v1/missions/{id}`` (status and
  path), ``GET /v1/missions/{id}/belief.png`` (picture) and ``belief.json`` (GP mean and std
  on the 30 x 30 grid, metres and reading units), ``DELETE /v1/missions/{id}``,
  ``GET /v1/health``.

Every mission call needs ``Authorization: Bearer TOKEN`` with the token its creation
returned (401 without one; another mission's token gets 404, as an unknown mission does).
With an admin token configured (``ServiceConfig.admin_token``, off by default) creating a
mission needs ``Authorization: Bearer ADMIN_TOKEN`` and ``/v1/health`` shows its details
only to it. Bad input gets a 4xx whose ``detail`` names the field (``loc``) and never
touches any mission: 422 for malformed JSON, missing or mistyped fields, NaN/infinite
numbers, positions outside the arena, readings outside the mission's value range (unless
the service clips them), a non-positive or absurd budget, an arena that is not a sane
square, start == destination, or a planner the service was not started with (the service
never imports a module or opens a path a client names); 409 for a mission that is done or
expired, a request number out of order, or a mission at its request limit; 413 for a body
over the size limit; 429 (with ``Retry-After``) over a rate or mission limit.

**Idempotent requests**: a measurements request may carry ``seq``, its number in the
mission (1 for the first). The request numbered one more than the last logged one is
applied; a repeat of a logged number (a retry after a timeout or a lost answer) gets the
recorded answer and changes nothing; any other number gets 409 naming the expected one.
Without ``seq`` every request is applied, as before.

**One state per mission**: each mission has one lock (from a guarded registry); loading a
mission (from memory or by replaying its log), applying a request and logging it all happen
under it, and a request changes the mission in memory only if its log entry was written
(on any failure the in-memory mission is dropped and rebuilt from the log when next used).
A delete takes the same lock and is final. At most ``workers`` decisions run at once, so
one mission's slow RAOr decision does not hold up the others beyond the machine's cores.

**Bounded work**: ``ServiceConfig`` caps the samples per request, the readings a request
and a mission feed to the GP (thinned by distance along the reported path), the requests
per mission, the requests queued on one mission, the open missions (idle missions expire)
and the request rates per mission and per client address; missions are kept in an LRU
cache of ``cached_missions``; ended missions' log rows can be purged (``purge_after_s``).

Persistence: :class:`~offripp.deploy.store.MissionStore` under ``state_dir`` (one process
per folder). Open missions are rebuilt after a restart (also after SIGKILL) by replaying
their log on first access; the replayed mission is in exactly the state the killed service
had, the network planners' LSTM state included, so the next waypoint is the one it would
have answered. Each mission's belief settings (``alpha``, reading caps, value policy,
arena margin) are saved with it, so a restart with other settings leaves open missions
unchanged; missions logged before settings were saved replay with the service's
``alpha`` and accept any finite reading, as they did.
"""

from __future__ import annotations

import io
import json
import math
import secrets
import sys
import threading
import time
from collections import OrderedDict
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass, field
from typing import Annotated, Any, AsyncIterator, Iterator, Sequence

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field

from offripp import __version__
from offripp.config import ConfigBase, ConfigError
from offripp.deploy.arena import DeployError
from offripp.deploy.online import VALUE_POLICIES, Decision, MissionConfig, OnlinePlanner
from offripp.deploy.store import SYNCHRONOUS_MODES, MissionStore, token_digest
from offripp.parallel import blas_controller

MAX_NODES = 2000
MAX_SAMPLES = 10_000  # the schema's bound; ServiceConfig.max_samples_per_request may be lower
_SEED_LIMIT = 2**31 - 2
# Buckets of idle clients are forgotten beyond this many (a full bucket carries no state).
_MAX_BUCKETS = 10_000


@dataclass
class ServiceConfig(ConfigBase):
    """``offripp serve`` settings (every limit is here, in ``offripp serve --help`` and in
    docs/deploy.md)."""

    planners: tuple[str, ...] = ("greedy",)
    state_dir: str = "runs/serve"
    alpha: float = 1e-4  # GP reading noise variance (normalised units) of new missions
    workers: int = 4  # decisions computed at once
    max_body_bytes: int = 2_000_000
    cached_missions: int = 128  # missions kept in memory (LRU); others are replayed from the log when used
    default_num_nodes: int = 400
    max_num_nodes: int = 1000  # roadmap points of a mission (memory grows with their square: ~10 MB at 1000)
    arena_margin: float = 0.0  # metres outside the arena still accepted (clipped onto it)
    value_policy: str = "refuse"  # readings beyond value_tolerance outside value_range: "refuse" (422) or "clip"
    value_tolerance: float = 0.5  # fraction of the value range a reading may lie outside it (sensor noise)
    max_samples_per_request: int = MAX_SAMPLES
    max_readings_per_request: int = 200  # readings one request feeds to the GP (thinned by distance)
    max_readings_per_mission: int = 1000  # readings one mission feeds to the GP
    max_requests_per_mission: int = 1000  # measurements requests per mission (409 beyond; a replay redoes them all)
    max_waiting_per_mission: int = 8  # requests queued on one mission's lock (429 beyond)
    max_open_missions: int = 1000  # open missions (429 for a new one beyond)
    mission_expiry_s: float = 86_400.0  # an open mission idle this long expires (0: never)
    purge_after_s: float = 0.0  # ended missions' log rows are deleted this long after their end (0: kept)
    mission_rate: float = 20.0  # requests per second per mission (token bucket; 0: no limit)
    mission_burst: int = 40
    create_rate: float = 2.0  # mission creations per second per client address (0: no limit)
    create_burst: int = 100
    max_inflight_per_client: int = 32  # requests in flight at once per client address (429 beyond; 0: off)
    admin_token: str | None = None  # required for creation and health details when set
    synchronous: str = "FULL"  # SQLite synchronous: FULL survives a power loss, NORMAL only a crash

    def validate(self) -> None:
        if not self.planners:
            raise ConfigError("ServiceConfig.planners: give at least one planner spec")
        if self.workers < 1 or self.max_body_bytes < 1024 or self.cached_missions < 1:
            raise ConfigError("ServiceConfig: workers >= 1, max_body_bytes >= 1024, cached_missions >= 1")
        if self.value_policy not in VALUE_POLICIES:
            raise ConfigError(f"ServiceConfig.value_policy must be one of {VALUE_POLICIES}, got {self.value_policy!r}")
        if self.synchronous.upper() not in SYNCHRONOUS_MODES:
            raise ConfigError(f"ServiceConfig.synchronous must be one of {SYNCHRONOUS_MODES}")
        if not 18 <= self.default_num_nodes <= self.max_num_nodes <= MAX_NODES:
            raise ConfigError(f"ServiceConfig: needs 18 <= default_num_nodes <= max_num_nodes <= {MAX_NODES}")
        if not 0 <= self.max_samples_per_request <= MAX_SAMPLES:
            raise ConfigError(f"ServiceConfig.max_samples_per_request must be in [0, {MAX_SAMPLES}]")
        if min(self.max_readings_per_request, self.max_readings_per_mission, self.max_requests_per_mission,
               self.max_waiting_per_mission, self.max_open_missions, self.mission_burst, self.create_burst) < 1:
            raise ConfigError("ServiceConfig: the reading, request, mission and burst limits must be >= 1")
        if min(self.mission_expiry_s, self.purge_after_s, self.mission_rate, self.create_rate, self.arena_margin,
               self.max_inflight_per_client) < 0:
            raise ConfigError("ServiceConfig: mission_expiry_s, purge_after_s, mission_rate, create_rate, "
                              "arena_margin and max_inflight_per_client must be >= 0 (0: no expiry / kept / no limit)")
        if self.admin_token is not None and len(self.admin_token) < 16:
            raise ConfigError("ServiceConfig.admin_token: use at least 16 characters")

    def mission_config(self) -> MissionConfig:
        """The belief settings of a new mission (saved with it)."""
        return MissionConfig(alpha=self.alpha, arena_margin=self.arena_margin, value_policy=self.value_policy,
                             value_tolerance=self.value_tolerance,
                             max_readings_per_decision=self.max_readings_per_request,
                             max_readings=self.max_readings_per_mission)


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
                                             description="odometer metres since the last decision (0 or absent: "
                                                         "the reported path is charged)")] = None
    seq: Annotated[int | None, Field(ge=1, le=2**62, description="this request's number in the mission (1 = the "
                                                                  "first): a repeat gets the recorded answer")] = None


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
    seq: int = Field(0, description="the number of this request in the mission's log")
    repeated: bool = Field(False, description="a repeat of a logged request: the recorded answer, nothing applied")
    readings_used: int = Field(0, description="readings this request fed to the GP")
    readings_capped: int = Field(0, description="readings dropped by the per-request or per-mission reading cap")
    values_clipped: int = Field(0, description="readings clipped into the value range (value_policy clip)")
    warnings: list[str] = []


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
    seq: int = Field(0, description="measurements requests logged (the next seq is this + 1)")


# ----------------------------------------------------------------------------- errors
class ServiceError(Exception):
    """An answer other than 2xx, with the field it concerns."""

    def __init__(self, status: int, field_name: str, message: str, retry_after: float | None = None) -> None:
        super().__init__(message)
        self.status, self.field_name, self.message = status, field_name, message
        self.retry_after = retry_after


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


# Where an error's field lives when its name alone does not say.
_LOCATIONS = {"seq": "body", "samples": "body", "Authorization": "header", "rate": "request"}


# ----------------------------------------------------------------------------- limits
class RateLimiter:
    """Token buckets by key: ``rate`` per second, up to ``burst`` at once (rate 0: no limit)."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = float(rate), float(burst)
        self._buckets: dict[str, tuple[float, float]] = {}  # key -> (tokens, time)
        self._lock = threading.Lock()

    def take(self, key: str, what: str) -> None:
        """Spend one token of ``key``; ServiceError 429 with Retry-After when there is none."""
        if not self.rate:
            return
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                raise ServiceError(429, "rate", f"too many {what}: at most {self.rate:g} per second "
                                                f"(bursts of {self.burst:g})", retry_after=(1.0 - tokens) / self.rate)
            self._buckets[key] = (tokens - 1.0, now)
            if len(self._buckets) > _MAX_BUCKETS:  # forget idle clients (their buckets have refilled)
                full = [k for k, (t, at) in self._buckets.items() if t + (now - at) * self.rate >= self.burst]
                for k in full:
                    del self._buckets[k]


class MissionLocks:
    """One lock per mission, from a registry guarded by its own lock: every request on a
    mission, from loading it to logging it, runs under the mission's one lock. An entry
    lives while a request holds or waits for it; more than ``max_waiting`` at once get 429."""

    def __init__(self, max_waiting: int) -> None:
        self.max_waiting = max_waiting
        self._guard = threading.Lock()
        self._entries: dict[str, list[Any]] = {}  # mission id -> [lock, requests holding or waiting]

    @contextmanager
    def hold(self, mission_id: str) -> Iterator[None]:
        with self._guard:
            entry = self._entries.setdefault(mission_id, [threading.Lock(), 0])
            if entry[1] >= self.max_waiting:
                raise ServiceError(429, "mission_id", f"{entry[1]} requests are already queued on mission "
                                                      f"{mission_id}; wait for their answers", retry_after=1.0)
            entry[1] += 1
        try:
            with entry[0]:
                yield
        finally:
            with self._guard:
                entry[1] -= 1
                if entry[1] == 0:
                    del self._entries[mission_id]


# ----------------------------------------------------------------------------- missions
@dataclass
class _Mission:
    """A mission's state in memory; used only under the mission's lock."""

    mission_id: str
    request: dict[str, Any]
    online: OnlinePlanner
    seq: int = 0  # measurements requests applied (= logged)
    waypoints: list[tuple[float, float]] = field(default_factory=list)
    last: Decision | None = None


def _apply(online: OnlinePlanner, body: dict[str, Any]) -> Decision:
    """One measurements request on a mission (live and in replay alike)."""
    for sample in body.get("samples", []):
        online.observe(sample["position"], sample["value"])
    return online.next_waypoint(body["position"], travelled=body.get("travelled"))


_ANSWER_FIELDS = ("remaining_budget", "done", "cov_trace", "decision_ms", "destination_reachable", "node",
                  "belief_ms", "planner_ms", "readings_used", "readings_capped", "values_clipped")


def _answer(decision: dict[str, Any], seq: int, repeated: bool = False) -> dict[str, Any]:
    """The measurements answer of a decision (``Decision.to_dict()``, live or as logged)."""
    answer = {key: decision.get(key, 0) for key in _ANSWER_FIELDS}
    answer.update(waypoint=list(decision["waypoint"]), seq=seq, repeated=repeated, warnings=[])
    if answer["values_clipped"]:
        answer["warnings"].append(f"{answer['values_clipped']} reading(s) outside the value range were clipped")
    if answer["readings_capped"]:
        answer["warnings"].append(f"{answer['readings_capped']} reading(s) not used: over the readings limit of a "
                                  f"request or a mission (thinned by distance along the path)")
    return answer


# Missions logged before belief settings were saved with them: the service's alpha, and
# readings were taken as they came (the value check did not exist).
_LEGACY_VALUE_TOLERANCE = 1e6


class PlanningService:
    """Missions, their planners and their log (the app's state)."""

    def __init__(self, config: ServiceConfig) -> None:
        config.validate()
        self.config = config
        self.mission_config = config.mission_config()
        for spec in config.planners:  # fail at start-up, not at the first mission
            OnlinePlanner.from_spec(spec, config=self.mission_config)
        self.store = MissionStore(config.state_dir, synchronous=config.synchronous)
        self._missions: OrderedDict[str, _Mission] = OrderedDict()  # LRU cache
        self._missions_lock = threading.Lock()
        self._locks = MissionLocks(config.max_waiting_per_mission)
        self._create_lock = threading.Lock()
        self._deciding = threading.BoundedSemaphore(config.workers)
        self._mission_rate = RateLimiter(config.mission_rate, config.mission_burst)
        self._create_rate = RateLimiter(config.create_rate, config.create_burst)
        if "torch" in sys.modules:
            import torch

            torch.set_num_threads(1)  # one core per decision; concurrent missions use the others
        # The same for BLAS: the GP's small products only contend with more threads (2 to 20
        # times slower on a busy 2-core machine, docs/deploy.md).
        self._blas_limit = blas_controller().limit(limits=1, user_api="blas")

    def close(self) -> None:
        """Close the log (and release the state directory); BLAS threads as they were."""
        self.store.close()
        self._blas_limit.restore_original_limits()

    # -------------------------------------------------------------- helpers
    def _config_of(self, request: dict[str, Any]) -> MissionConfig:
        saved = request.get("mission_config")
        if saved is None:  # logged before settings were saved with the mission
            return MissionConfig(alpha=self.config.alpha, value_policy="clip", value_tolerance=_LEGACY_VALUE_TOLERANCE)
        return MissionConfig.from_dict(saved)

    def _start(self, request: dict[str, Any]) -> tuple[OnlinePlanner, Decision]:
        online = OnlinePlanner.from_spec(request["planner"], seed=request["seed"], config=self._config_of(request))
        decision = online.start(arena=request["arena"], start=request["start"], destination=request["destination"],
                                budget=request["budget"], num_nodes=request["num_nodes"], seed=request["seed"],
                                value_range=request["value_range"])
        return online, decision

    def _cache(self, mission: _Mission) -> None:
        with self._missions_lock:
            self._missions[mission.mission_id] = mission
            self._missions.move_to_end(mission.mission_id)
            while len(self._missions) > self.config.cached_missions:
                self._missions.popitem(last=False)  # least recently used; replayed from the log when used again

    def _evict(self, *mission_ids: str) -> None:
        with self._missions_lock:
            for mission_id in mission_ids:
                self._missions.pop(mission_id, None)

    def _authorised(self, mission_id: str, token: str) -> dict[str, Any]:
        """The caller's mission row; 404 for an unknown or deleted mission or another token."""
        row = self.store.mission(mission_id)
        if row is None or row["status"] == "deleted" or not secrets.compare_digest(row["token_sha256"],
                                                                                  token_digest(token)):
            raise ServiceError(404, "mission_id", f"no mission {mission_id!r} for this token")
        return row

    @contextmanager
    def _held(self, mission_id: str, token: str) -> Iterator[dict[str, Any]]:
        """The mission's lock and its fresh row (a delete that won the lock is seen here)."""
        self._authorised(mission_id, token)  # before queueing: strangers cannot fill the queue
        self._mission_rate.take(mission_id, f"requests on mission {mission_id}")
        with self._locks.hold(mission_id):
            yield self._authorised(mission_id, token)

    def _load(self, mission_id: str, row: dict[str, Any]) -> _Mission:
        """The mission in memory (LRU) or replayed from its log; call under its lock."""
        with self._missions_lock:
            mission = self._missions.get(mission_id)
            if mission is not None:
                self._missions.move_to_end(mission_id)
                return mission
        try:
            with self._deciding:
                mission = self._replay(mission_id, row)
        except (DeployError, ConfigError) as err:
            raise ServiceError(409, "mission_id", f"mission {mission_id} cannot be rebuilt from its log: {err}") from None
        self._cache(mission)
        return mission

    def _replay(self, mission_id: str, row: dict[str, Any]) -> _Mission:
        online, decision = self._start(row["request"])
        mission = _Mission(mission_id, row["request"], online, waypoints=[decision.waypoint], last=decision)
        for body in self.store.events(mission_id):
            mission.last = _apply(online, body)
            mission.waypoints.append(mission.last.waypoint)
            mission.seq += 1
        return mission

    def _expired(self, mission_id: str, row: dict[str, Any]) -> bool:
        expiry = self.config.mission_expiry_s
        if row["status"] == "open" and expiry and time.time() - row["updated"] > expiry:
            self.store.expire(time.time() - expiry)
            return True
        return row["status"] == "expired"

    # -------------------------------------------------------------- endpoints
    def check_admin(self, token: str | None) -> None:
        """401 unless no admin token is configured or ``token`` is it."""
        if self.config.admin_token is not None and not (
                token and secrets.compare_digest(token_digest(token), token_digest(self.config.admin_token))):
            raise ServiceError(401, "Authorization", "this service needs its admin token ('Authorization: Bearer "
                                                     "ADMIN_TOKEN') to create missions")

    def create(self, body: MissionRequest, client: str = "") -> dict[str, Any]:
        self._create_rate.take(client, "new missions from this address")
        planner = body.planner or self.config.planners[0]
        if planner not in self.config.planners:
            raise ServiceError(422, "planner", f"planner {planner!r} is not served here; choose one of "
                                               f"{list(self.config.planners)}")
        if body.num_nodes is not None and body.num_nodes > self.config.max_num_nodes:
            raise ServiceError(422, "num_nodes", f"at most {self.config.max_num_nodes} roadmap points here, "
                                                 f"got {body.num_nodes}")
        request = body.model_dump()
        request.update(planner=planner, num_nodes=body.num_nodes or self.config.default_num_nodes,
                       seed=body.seed if body.seed is not None else secrets.randbelow(_SEED_LIMIT),
                       value_range=body.value_range or [0.0, 1.0], mission_config=self.mission_config.to_dict())
        with self._deciding:
            online, decision = self._start(request)
        mission_id, token = secrets.token_hex(8), secrets.token_urlsafe(24)
        status = "done" if decision.done else "open"
        with self._create_lock:  # count and insert together: the limit holds under concurrent creations
            if self.config.mission_expiry_s:
                self._evict(*self.store.expire(time.time() - self.config.mission_expiry_s))
            if self.config.purge_after_s:
                self.store.purge(time.time() - self.config.purge_after_s)
            if status == "open" and self.store.count_open() >= self.config.max_open_missions:
                raise ServiceError(429, "mission_id", f"the service has {self.config.max_open_missions} open "
                                                      f"missions, its limit; end (DELETE) finished ones",
                                   retry_after=60.0)
            self.store.create(mission_id, token, request, status)
        self._cache(_Mission(mission_id, request, online, waypoints=[decision.waypoint], last=decision))
        return {"mission_id": mission_id, "token": token, "waypoint": list(decision.waypoint),
                "remaining_budget": decision.remaining_budget, "done": decision.done}

    def measure(self, mission_id: str, token: str, body: MeasurementsRequest) -> dict[str, Any]:
        payload = body.model_dump()
        if payload["seq"] is None:
            del payload["seq"]  # logged as a client that sends none sent it
        with self._held(mission_id, token) as row:
            mission = self._load(mission_id, row)
            if body.seq is not None and body.seq <= mission.seq:  # a retry: the recorded answer
                recorded = self.store.event(mission_id, body.seq)
                if recorded is None or recorded["request"] != payload:
                    raise ServiceError(409, "seq", f"request {body.seq} of mission {mission_id} was a different "
                                                   f"request; the next request is seq {mission.seq + 1}")
                return _answer(recorded["decision"], body.seq, repeated=True)
            if body.seq is not None and body.seq != mission.seq + 1:
                raise ServiceError(409, "seq", f"expected seq {mission.seq + 1} (requests logged: {mission.seq}), "
                                               f"got {body.seq}")
            status = "expired" if self._expired(mission_id, row) else row["status"]
            if status != "open" or (mission.last is not None and mission.last.done):
                raise ServiceError(409, "mission_id", f"mission {mission_id} is {status}; start a new one")
            if mission.seq >= self.config.max_requests_per_mission:
                raise ServiceError(409, "mission_id", f"mission {mission_id} reached the limit of "
                                                      f"{self.config.max_requests_per_mission} requests")
            online = mission.online
            # Validate everything before the mission sees any of it: a refused request
            # leaves the mission exactly as it was.
            if len(payload["samples"]) > self.config.max_samples_per_request:
                raise ServiceError(422, "samples", f"at most {self.config.max_samples_per_request} samples per "
                                                   f"request, got {len(payload['samples'])}")
            for i, sample in enumerate(payload["samples"]):
                try:
                    online.check_reading(sample["position"], sample["value"])
                except DeployError as err:
                    raise ServiceError(422, f"samples.{i}.{_deploy_field(err)}", str(err)) from None
            online.arena.check(payload["position"], "position")
            try:
                with self._deciding:
                    decision = _apply(online, payload)
                record = decision.to_dict()
                self.store.append(mission_id, mission.seq + 1, payload, record, "done" if decision.done else "open")
            except BaseException:
                # The planner may be ahead of the log: forget it, the log rebuilds it.
                self._evict(mission_id)
                raise
            mission.seq += 1
            mission.last = decision
            mission.waypoints.append(decision.waypoint)
            return _answer(record, mission.seq)

    def status(self, mission_id: str, token: str) -> dict[str, Any]:
        with self._held(mission_id, token) as row:
            mission = self._load(mission_id, row)
            online = mission.online
            status = "expired" if self._expired(mission_id, row) else row["status"]
            return {"mission_id": mission_id, "status": status, "planner": mission.request["planner"],
                    "request": mission.request, "remaining_budget": online.remaining_budget,
                    "done": bool(mission.last and mission.last.done), "cov_trace": float(online.belief.cov_trace),
                    "decisions": len(online.decisions), "readings": online.readings_received,
                    "path": [list(p) for p in online.reported_path], "waypoints": [list(w) for w in mission.waypoints],
                    "seq": mission.seq}

    def belief_png(self, mission_id: str, token: str) -> bytes:
        with self._held(mission_id, token) as row:
            mission = self._load(mission_id, row)
            with self._deciding:  # matplotlib takes a core for a while
                return render_belief(mission.online, mission.waypoints[-1])

    def belief(self, mission_id: str, token: str) -> dict[str, Any]:
        with self._held(mission_id, token) as row:
            online = self._load(mission_id, row).online
            low, high = online.value_range
            return {"grid": online.arena.to_metres(online.belief.grid).tolist(),
                    "mean": (online.belief.grid_mean * (high - low) + low).tolist(),
                    "std": (np.sqrt(online.belief.grid_var) * (high - low)).tolist(),
                    "cov_trace": float(online.belief.cov_trace)}

    def delete(self, mission_id: str, token: str) -> dict[str, Any]:
        with self._held(mission_id, token):
            self.store.set_status(mission_id, "deleted")
            self._evict(mission_id)
        return {"mission_id": mission_id, "status": "deleted"}

    def health(self, token: str | None) -> dict[str, Any]:
        """Liveness for anyone; planners and open missions only to the admin (when configured)."""
        answer: dict[str, Any] = {"status": "ok", "version": __version__}
        if self.config.admin_token is None or (token and secrets.compare_digest(
                token_digest(token), token_digest(self.config.admin_token))):
            answer.update(planners=list(self.config.planners), open_missions=self.store.count_open())
        return answer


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
async def _send_error(send: Any, status: int, loc: list[Any], message: str, kind: str,
                      headers: Sequence[tuple[bytes, bytes]] = ()) -> None:
    """Answer a plain-ASGI middleware's refusal: ``status`` with the app's JSON error body."""
    body = json.dumps(_detail(loc, message, kind)).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *headers]})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """ASGI middleware: 413 for a request body over ``limit`` bytes, by its
    Content-Length or, for a chunked body, by reading it (then replayed to the app). Plain
    ASGI rather than an ``@app.middleware`` function, which wraps every request in an
    extra task and stream."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app, self.limit = app, limit

    async def _refuse(self, send: Any) -> None:
        await _send_error(send, 413, ["body"], f"request body over {self.limit} bytes", "too_large")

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


class InFlightLimit:
    """ASGI middleware: 429 (``Retry-After: 1``) for a request from a client address that has
    ``limit`` requests in flight already. The endpoints run in the server's thread pool (40
    threads), and a request waiting for a mission's lock holds one, so a client spreading its
    requests over many missions could otherwise hold every thread (the per-mission limits do
    not stop it); the default of 32 leaves other clients threads. The counts live on the event
    loop's thread, so a plain dict needs no lock; ``limit`` 0 turns the check off."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app, self.limit = app, limit
        self.in_flight: dict[str, int] = {}

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http" or not self.limit:
            return await self.app(scope, receive, send)
        client = scope.get("client")
        address = client[0] if client else ""
        count = self.in_flight.get(address, 0)
        if count >= self.limit:
            return await _send_error(send, 429, ["request", "client"],
                                     f"{count} requests from this address are in flight already (at most "
                                     f"{self.limit}); retry when one has finished", "offripp",
                                     [(b"retry-after", b"1")])
        self.in_flight[address] = count + 1
        try:
            await self.app(scope, receive, send)
        finally:
            left = self.in_flight[address] - 1
            if left:
                self.in_flight[address] = left
            else:
                del self.in_flight[address]  # no entry per address ever seen


def create_app(config: ServiceConfig) -> FastAPI:
    """The FastAPI application of ``offripp serve``."""
    service = PlanningService(config)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        service.close()  # releases the state directory for the next process

    app = FastAPI(title="offripp planning service", version=__version__, lifespan=lifespan,
                  description="Online informative path planning for robots (offripp.deploy).")
    app.state.service = service
    bearer = HTTPBearer(auto_error=False)

    # async: a plain function dependency would be run in the thread pool, one more thread
    # hop per request (about a millisecond on a busy core) for a string comparison.
    async def token(credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> str:
        if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
            raise ServiceError(401, "Authorization", "send the mission's token as 'Authorization: Bearer TOKEN'")
        return credentials.credentials

    async def optional_token(credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> str | None:
        return credentials.credentials if credentials is not None else None

    @app.exception_handler(ServiceError)
    def _service_error(request: Request, err: ServiceError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if err.status == 401 else {}
        if err.retry_after is not None:
            headers["Retry-After"] = str(max(1, math.ceil(err.retry_after)))
        where = _LOCATIONS.get(err.field_name, "body" if "." in err.field_name or err.status == 422 else "path")
        return JSONResponse(_detail([where, *err.field_name.split(".")], err.message, "offripp"),
                            status_code=err.status, headers=headers or None)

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
    # added last, so it runs first: a refused request costs no body read
    app.add_middleware(InFlightLimit, limit=config.max_inflight_per_client)

    @app.get("/v1/health")
    def health(auth: str | None = Depends(optional_token)) -> dict[str, Any]:
        """Liveness; the planners and the open missions too (to the admin only, when an
        admin token is configured)."""
        return service.health(auth)

    @app.post("/v1/missions", status_code=201, response_model=MissionCreated)
    def create_mission(request: Request, body: MissionRequest,
                       auth: str | None = Depends(optional_token)) -> dict[str, Any]:
        service.check_admin(auth)
        return service.create(body, client=request.client.host if request.client else "")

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
          f"state: {config.state_dir}; admin token: {'on' if config.admin_token else 'off'})", flush=True)
    uvicorn.run(app, host=host, port=port, log_level="warning", access_log=False)


__all__ = ["InFlightLimit", "MissionLocks", "MissionRequest", "MeasurementsRequest", "PlanningService", "RateLimiter", "ServiceConfig",
           "create_app", "render_belief", "run_service"]
