"""The HTTP application of ``sfmap serve`` (FastAPI): routes, limits, errors and metrics.

Requests are checked here (token, body size, fields, session order) and localized by the
worker processes of :mod:`.pool`; every refusal is a JSON ``{"error", "field"}`` with a 4xx
status, and the server keeps serving after each.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..localize import LocalizerConfig
from .inputs import FIELDS, QueryInputs, parse_inputs
from .pool import WorkerGone, WorkerPool
from .sessions import Session, SessionTable
from .worker import RequestError

__all__ = ["ServeSettings", "create_app"]

#: Image media types a raw request body may declare.
IMAGE_TYPES = ("image/jpeg", "image/png", "image/webp", "application/octet-stream")


@dataclass(frozen=True)
class ServeSettings:
    """What ``sfmap serve`` serves and how (its options)."""

    map_path: str
    config: LocalizerConfig = field(default_factory=LocalizerConfig)
    workers: int = 1
    token: str | None = None
    max_body_bytes: int = 20 * 1024 * 1024
    #: Localize requests waiting or running at once; more are answered 503 + Retry-After.
    max_queue: int = 32
    session_idle_s: float = 300.0
    max_sessions: int = 10_000
    request_timeout_s: float = 60.0
    cors_origins: tuple[str, ...] = ()
    tiled: dict[str, Any] = field(default_factory=dict)


class _Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("sfmap_requests", "HTTP requests by route and status code",
                                ["route", "code"], registry=self.registry)
        self.statuses = Counter("sfmap_localize_status", "Localize answers by status",
                                ["status"], registry=self.registry)
        self.latency = Histogram("sfmap_request_seconds", "Request latency by route",
                                 ["route"], registry=self.registry,
                                 buckets=(0.025, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1, 2, 5, 10))
        self.sessions = Gauge("sfmap_sessions", "Open device sessions", registry=self.registry)
        self.queue = Gauge("sfmap_queue", "Localize requests waiting or running",
                           registry=self.registry)
        self.restarts = Gauge("sfmap_worker_restarts", "Worker processes started again",
                              registry=self.registry)


def _error(status: int, message: str, field_name: str | None = None,
           headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": message, "field": field_name}, status_code=status,
                        headers=headers)


def create_app(settings: ServeSettings, pool: WorkerPool | None = None) -> FastAPI:
    """The application for ``settings``, over ``pool`` (default: a new one of
    ``settings.workers``); the workers start with the app (lifespan) unless the caller
    started them already (``sfmap serve`` does, to report a map they cannot open before
    it listens)."""
    pool = pool or WorkerPool(settings.map_path, settings.config, settings.workers,
                              settings.tiled)
    sessions = SessionTable(settings.session_idle_s)
    metrics = _Metrics()
    state = _State()

    async def expire_idle() -> None:
        while True:
            await asyncio.sleep(min(settings.session_idle_s / 4, 5.0))
            for session in sessions.expire():
                with contextlib.suppress(WorkerGone, RequestError):
                    await pool.call(session.worker, "close", session.id,
                                    generation=session.generation)
            metrics.sessions.set(len(sessions))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await pool.start()
        state.map = await pool.call(0, "map", None)
        expiry = asyncio.create_task(expire_idle())
        try:
            yield
        finally:
            expiry.cancel()
            await pool.close()

    app = FastAPI(title="sfmap serve", lifespan=lifespan,
                  description="Visual geo-localization against an sfmap map: device sessions, "
                              "one-shot queries, OGC GeoPose answers.")
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins),
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "Content-Type"])

    async def authorised(request: Request) -> None:
        if settings.token is None:
            return
        given = request.headers.get("authorization", "")
        scheme, _, token = given.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(
                token.strip().encode(), settings.token.encode()):
            raise RequestError(401, "Authorization", "a bearer token is required")

    @app.middleware("http")
    async def count(request: Request, call_next: Any) -> Response:
        started = time.perf_counter()
        response: Response = await call_next(request)
        route = request.scope.get("route")
        name = getattr(route, "path", "unmatched")
        metrics.requests.labels(name, str(response.status_code)).inc()
        metrics.latency.labels(name).observe(time.perf_counter() - started)
        return response

    @app.exception_handler(RequestError)
    async def refused(request: Request, exc: RequestError) -> JSONResponse:
        headers = {401: {"WWW-Authenticate": "Bearer"}, 503: {"Retry-After": "1"}}.get(exc.status)
        return _error(exc.status, exc.message, exc.field, headers)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {}
        where = [str(p) for p in first.get("loc", ()) if p not in ("body", "query", "path")]
        return _error(422, str(first.get("msg", "invalid request")), ".".join(where) or None)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return _error(exc.status_code, str(exc.detail))

    @app.exception_handler(Exception)
    async def internal(request: Request, exc: Exception) -> JSONResponse:
        return _error(500, f"internal error: {type(exc).__name__}")

    @app.get("/health")
    async def health() -> dict[str, Any]:
        """Whether every worker is up (no token needed: for load balancers)."""
        alive = [pool.alive(k) for k in range(pool.size)]
        return {"ok": all(alive), "workers": pool.size, "workers_alive": sum(alive),
                "worker_pids": pool.pids(), "sessions": len(sessions)}

    @app.get("/map", dependencies=[Depends(authorised)])
    async def map_info() -> Any:
        """The map served: datum, extent, frames, descriptor sets, image codecs."""
        return state.map

    @app.get("/metrics", dependencies=[Depends(authorised)])
    async def prometheus() -> Response:
        """Prometheus text: requests by route and code, latency, sessions, queue."""
        metrics.sessions.set(len(sessions))
        metrics.queue.set(state.queue)
        metrics.restarts.set(pool.restarts)
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.post("/sessions", status_code=201, dependencies=[Depends(authorised)])
    async def open_session() -> dict[str, Any]:
        """A device session: its own query history, factor-graph window and tile window."""
        if len(sessions) >= settings.max_sessions:
            raise RequestError(503, None, f"{settings.max_sessions} sessions are open")
        worker = min(range(pool.size), key=lambda k: (sessions.on_worker(k), k))
        generation = pool.generation(worker)
        session = sessions.create(worker, generation)
        try:
            await pool.call(worker, "open", session.id, generation=generation)
        except WorkerGone:
            sessions.remove(session.id)
            raise RequestError(503, None, "the worker is restarting; try again") from None
        metrics.sessions.set(len(sessions))
        return {"session": session.id, "worker": worker,
                "idle_expiry_s": settings.session_idle_s}

    @app.delete("/sessions/{session_id}", status_code=204, dependencies=[Depends(authorised)])
    async def close_session(session_id: str) -> Response:
        session = sessions.remove(session_id)
        if session is None:
            raise RequestError(404, "session", "no such session (expired, closed or never "
                                               "opened)")
        with contextlib.suppress(WorkerGone, RequestError):
            await pool.call(session.worker, "close", session.id, generation=session.generation)
        metrics.sessions.set(len(sessions))
        return Response(status_code=204)

    @app.post("/sessions/{session_id}/localize", dependencies=[Depends(authorised)])
    async def localize_in_session(session_id: str, request: Request) -> Response:
        """Localize one image of a session's stream (see the README for the fields)."""
        session = sessions.get(session_id)
        if session is None:
            raise RequestError(404, "session", "no such session (expired, closed or never "
                                               "opened): open a new one")
        return await _localize(request, session)

    @app.post("/localize", dependencies=[Depends(authorised)])
    async def localize_once(request: Request) -> Response:
        """Localize one image on its own (no history, no factor graph)."""
        return await _localize(request, None)

    async def _localize(request: Request, session: Session | None) -> Response:
        if state.queue >= settings.max_queue:
            raise _Busy()
        state.queue += 1
        try:
            image, fields = await _read_request(request, settings.max_body_bytes)
            inputs = parse_inputs(fields, request.headers.get("accept", ""))
            if session is None:
                answer = await _call(pool.least_loaded(), inputs.payload(image))
            else:
                answer = await _in_session(session, inputs, image)
        finally:
            state.queue -= 1
        metrics.statuses.labels(answer["result"]["status"]).inc()
        if inputs.geopose_only:
            if answer["geopose"] is None:
                return _error(404, f"no geo-pose for this image: {answer['result']['status']} "
                                   f"{answer['result']['detail']}".strip(), "image")
            return JSONResponse(answer["geopose"], media_type="application/geopose+json")
        return JSONResponse({"session": None if session is None else session.id, **answer})

    async def _in_session(session: Session, inputs: QueryInputs, image: bytes
                          ) -> dict[str, Any]:
        if inputs.timestamp_ns is None:
            raise RequestError(422, "timestamp_ns", "a session's queries need their time "
                                                    "(timestamp_ns or timestamp_s)")
        async with session.lock:  # one at a time, in the order they came
            if sessions.get(session.id) is not session:
                raise RequestError(404, "session", "the session ended while this request "
                                                   "waited")
            last = session.last_timestamp_ns
            if last is not None and inputs.timestamp_ns <= last:
                raise RequestError(409, "timestamp_ns", f"{inputs.timestamp_ns} is not after "
                                                        f"the session's last query ({last})")
            answer = await _call(session.worker, inputs.payload(image), session)
            session.last_timestamp_ns = inputs.timestamp_ns
            session.last_used = time.monotonic()
            return answer

    async def _call(worker: int, payload: dict[str, Any], session: Session | None = None
                    ) -> Any:
        """Localize on ``worker``, in ``session``'s track (a fresh one without)."""
        try:
            return await asyncio.wait_for(
                pool.call(worker, "localize", None if session is None else session.id,
                          payload, None if session is None else session.generation),
                settings.request_timeout_s)
        except WorkerGone:
            if session is not None:
                sessions.remove(session.id)
                raise RequestError(404, "session", "the session's worker restarted and its "
                                                   "history is gone: open a new session") \
                    from None
            raise _Busy() from None
        except TimeoutError:
            raise RequestError(503, None, "the localizer did not answer in "
                                          f"{settings.request_timeout_s:.0f} s") from None

    return app


@dataclass
class _State:
    queue: int = 0  # localize requests waiting or running
    map: dict[str, Any] | None = None  # what GET /map says (worker 0 tells at start)


class _Busy(RequestError):
    def __init__(self) -> None:
        super().__init__(503, None, "the server is busy: retry after a second")


async def _read_request(request: Request, limit: int) -> tuple[bytes, dict[str, str]]:
    """The image and the fields of a localize request: a raw image body with the fields as
    query parameters, or a multipart form with an ``image`` part and the fields."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise RequestError(413, "image", f"the body is {declared} bytes, above the limit of "
                                         f"{limit}")
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    fields = dict(request.query_params)
    if kind == "multipart/form-data":
        async with request.form(max_files=1, max_fields=len(FIELDS),
                                max_part_size=limit) as form:
            upload = form.get("image")
            if upload is None or isinstance(upload, str):
                raise RequestError(422, "image", "the form has no image file part")
            image = await upload.read(limit + 1)
            fields.update({k: v for k, v in form.items() if isinstance(v, str)})
    elif kind in IMAGE_TYPES or not kind:
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise RequestError(413, "image", f"the body is above the limit of {limit} "
                                                 "bytes")
            chunks.append(chunk)
        image = b"".join(chunks)
    else:
        raise RequestError(415, "image", f"content type {kind!r}: send the image as "
                                         f"{', '.join(IMAGE_TYPES[:3])} or multipart/form-data")
    if len(image) > limit:
        raise RequestError(413, "image", f"the image is above the limit of {limit} bytes")
    if not image:
        raise RequestError(422, "image", "the request has no image")
    return image, fields
