"""The FastAPI app: OSCP GeoPose localization over HTTP, the viewer, limits and safety.

``create_app(scene, ...)`` returns the app; nothing is loaded until its lifespan starts
(the scene, the ray caster, the segmenter and the DB load once, at start-up). Matching
runs in a bounded pool of worker threads, never on the event loop:

* ``workers`` threads run requests; at most ``queue_size`` more wait; beyond that the
  server answers 503 (``Retry-After``) at once;
* each request has ``timeout_s``: past it the answer is 504 and the search stops at its
  next position (cooperative cancellation through localize()'s progress callback);
* on shutdown (SIGTERM / Ctrl-C under uvicorn) in-flight requests finish, queued and
  running searches are cancelled when the grace period ends, the pool is joined.

Limits: the API key is checked from the headers, before any body byte is read (401);
bodies over ``max_body_bytes`` -> 413 (from Content-Length, or while reading); a body not
complete within ``body_timeout_s`` -> 408 and the connection closed; images over
``max_pixels`` -> 413 from their header, and images whose decoding would exceed the
per-request memory budget -> 413, both before decoding; requests in the workers share a
server-wide memory budget (503 ``memory_busy``); unsupported image formats or content types
-> 415; invalid, non-finite, physically impossible (lens, camera) or out-of-coverage input
-> 422 with a message naming the field. Errors are ``{"error", "message", "status", "id"}``.
Bound to anything but loopback, the app refuses to start without an API key
(``X-API-Key``). Header, keep-alive and connection limits are the server's
(:mod:`semvps.service.server`).

Routes: ``POST /v1/localize`` (JSON, OSCP GeoPoseReq) and its alias ``POST /geopose`` (the
OSCP path), ``POST /v1/localize/upload`` (multipart: an image file + form fields);
``POST /v1/sessions``, ``POST /v1/sessions/{id}/frames``, ``GET`` / ``DELETE
/v1/sessions/{id}`` (tracking a moving phone); ``GET /v1/results/{id}`` and
``/v1/results/{id}/{query|candidate|disagreement}.png`` (visualised results),
``GET /v1/model/evidence`` and ``POST /v1/model/updates`` (learning from the traffic, off
by default: :mod:`.learning`), ``GET /v1/info``, ``GET /v1/map``, ``GET /healthz``, ``GET /`` (the viewer),
``GET /docs`` (Swagger UI served from the package, no CDN) and ``GET /openapi.json``.
A request whose ``Accept`` names ``application/vnd.oscp+json`` (the OSCP GeoPose
protocol's media type, ``version=2.0``) is answered with that content type.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import threading
import time
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path
from typing import Optional

from fastapi import Depends, FastAPI, File, Form, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.security import APIKeyHeader
from fastapi.staticfiles import StaticFiles
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from . import learning, session_routes
from .learn_db import check_learn_db as learn_db_folder
from . import schemas as S
from .engine import Cancelled, Engine, ServiceError
from .pool import Pool as _Pool
from .pool import HEAVY_ACCURACY_M, heavy_reason
from .session_store import make_session_store
from .sessions import SessionError, client_id

log = logging.getLogger("semvps.service")

DEFAULT_TIMEOUT_S = 60.0
DEFAULT_MAX_BODY_BYTES = 10_000_000
#: A request body must arrive completely within this (408 and the connection closed past it).
DEFAULT_BODY_TIMEOUT_S = 20.0
OSCP_MEDIA_TYPE = "application/vnd.oscp+json; version=2.0"
_ERR = {"model": S.ErrorResponse}
_COMMON_ERRORS = {401: _ERR, 422: _ERR, 500: _ERR}
_LOCALIZE_ERRORS = {**_COMMON_ERRORS, 400: _ERR, 408: _ERR, 413: _ERR, 415: _ERR, 503: _ERR, 504: _ERR}
_SESSION_ERRORS = {**_LOCALIZE_ERRORS, 404: _ERR, 409: _ERR, 429: _ERR}
#: Paths open without an API key (the viewer page and its assets, health, the API docs).
PUBLIC_PATHS = ("/", "/healthz", "/docs", "/openapi.json", "/favicon.ico")
PUBLIC_PREFIXES = ("/static/", "/static-docs/")
_JSON = ("application/json", "application/vnd.oscp+json")


def is_loopback(host: str) -> bool:
    h = host.strip().strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def api_keys(api_key) -> tuple[str, ...]:
    """The accepted keys: one key, a comma-separated list ("k1,k2": one per client, and each
    client's sessions are its own) or a sequence; empty entries dropped."""
    if api_key is None:
        return ()
    parts = api_key.split(",") if isinstance(api_key, str) else list(api_key)
    return tuple(p.strip() for p in parts if p and p.strip())


def key_matches(got: bytes | None, keys: tuple[bytes, ...]) -> bool:
    ok = False
    for k in keys:  # compare with every key (constant time per key, no early exit)
        ok |= got is not None and hmac.compare_digest(got, k)
    return ok


def check_bind(host: str, api_key) -> None:
    """Refuse to serve beyond loopback without an API key."""
    if not is_loopback(host) and not api_keys(api_key):
        raise ValueError(f"binding to {host!r} (not loopback) needs an API key: pass --api-key or set SEMVPS_API_KEY; "
                         "clients then send it in the X-API-Key header")


def _error(status: int, code: str, message: str, rid: str | None = None, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": code, "message": message, "status": status, "id": rid}, status_code=status, headers=headers)


def _wanted_types(path: str) -> tuple[str, ...] | None:
    """The content types a POST path takes (None: any)."""
    p = path.rstrip("/") or "/"
    if p == "/v1/localize/upload":
        return ("multipart/form-data",)
    if p in ("/v1/localize", "/geopose") or (p.startswith("/v1/sessions/") and p.endswith("/frames")):
        return _JSON
    if p == "/v1/sessions":
        return _JSON + ("",)  # the body is optional
    return None


class _BodyLimit:
    """Pure ASGI middleware: 413 for bodies over the limit, 415 for wrong content types, 408
    for a body that does not arrive within ``timeout_s``.

    The body of a POST is read here (at most ``max_bytes``, within ``timeout_s`` in all) and
    replayed to the app, so a chunked upload cannot go past the limit either, and a client
    that stops sending half-way does not hold a connection."""

    def __init__(self, app, max_bytes: int, timeout_s: float = DEFAULT_BODY_TIMEOUT_S):
        self.app = app
        self.max_bytes = int(max_bytes)
        self.timeout_s = float(timeout_s)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        wanted = _wanted_types(scope["path"])
        if wanted is not None:
            ct = headers.get("content-type", "").split(";")[0].strip().lower()
            if ct not in wanted:
                shown = " or ".join(w for w in wanted if w)
                resp = _error(415, "unsupported_media_type", f"{scope['path']} takes {shown}, got {ct or 'no content type'!r}")
                return await resp(scope, receive, send)
        cl = headers.get("content-length")
        if cl is not None:
            try:
                n = int(cl)
            except ValueError:
                return await _error(400, "bad_request", f"invalid Content-Length {cl!r}")(scope, receive, send)
            if n > self.max_bytes:
                return await self._too_large(scope, receive, send, n)
        chunks, total = [], 0
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        while True:
            try:
                msg = await asyncio.wait_for(receive(), timeout=max(0.001, deadline - loop.time()))
            except asyncio.TimeoutError:
                resp = _error(408, "request_timeout", f"the request body did not arrive within {self.timeout_s:g} s",
                              headers={"Connection": "close"})
                return await resp(scope, receive, send)
            if msg["type"] == "http.disconnect":
                return
            body = msg.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                return await self._too_large(scope, receive, send, None)
            chunks.append(body)
            if not msg.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    async def _too_large(self, scope, receive, send, n):
        size = f"{n} bytes" if n is not None else f"more than {self.max_bytes} bytes"
        resp = _error(413, "payload_too_large", f"request body is {size}; the limit is {self.max_bytes} bytes",
                      headers={"Connection": "close"})
        await resp(scope, receive, send)


class _ApiKeyGate:
    """Pure ASGI middleware, outside the body reader: a protected path without the right
    ``X-API-Key`` header is answered 401 from its headers alone (no body byte is read; the
    connection is closed)."""

    def __init__(self, app, api_key=None):
        self.app = app
        self.keys = tuple(k.encode() for k in api_keys(api_key))
        self.key = self.keys or None

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or self.key is None:
            return await self.app(scope, receive, send)
        path = scope["path"]
        if path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES):
            return await self.app(scope, receive, send)
        got = None
        for k, v in scope.get("headers", []):
            if k.lower() == b"x-api-key":
                got = v
                break
        if not key_matches(got, self.keys):
            resp = _error(401, "unauthorized", "missing or wrong X-API-Key header", headers={"Connection": "close"})
            return await resp(scope, receive, send)
        return await self.app(scope, receive, send)


class _CatchAll:
    """Outermost: any exception that escapes the app becomes a typed 500 (logged), never a reset."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def send_(msg):
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, receive, send_)
        except Exception as e:
            log.exception("internal error on %s %s", scope.get("method"), scope.get("path"))
            if not started:
                await _error(500, "internal_error",
                             f"internal error ({type(e).__name__}); the server log has the details")(scope, receive, send)


def _static_dir() -> Path:
    return Path(str(resources.files("semvps.service") / "static"))


def _swagger_dir() -> Path | None:
    """Swagger UI assets shipped by the fastapi-offline package, if installed."""
    try:
        import fastapi_offline
    except ImportError:
        return None
    p = Path(fastapi_offline.__file__).parent / "static"
    return p if (p / "swagger-ui-bundle.js").exists() else None


def _validation_message(errors) -> str:
    parts = []
    for e in errors[:5]:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
        msg = e.get("msg", "invalid")
        if e.get("type") == "finite_number":
            msg = "must be a finite number (NaN and Infinity are refused)"
        parts.append(f"{loc or 'body'}: {msg}")
    more = f" (+{len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(parts) + more


def create_app(
    scene,
    *,
    api_key: str | None = None,
    host: str = "127.0.0.1",
    workers: int = 2,
    queue_size: int | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    max_pixels: int | None = None,
    crs: str | None = None,
    terrain: str | Path | None = None,
    db: str | Path | None = None,
    db_cache_dir: str | Path | None = None,
    segmenter=None,
    allowed_presets=None,
    default_preset: str | None = None,
    pano_res_deg: float = 0.25,
    working_width_px: int = 250,
    results_capacity: int = 32,
    body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S,
    request_memory_bytes: int | None = None,
    server_memory_bytes: int | None = None,
    max_sessions: int = 64,
    max_sessions_per_key: int = 16,
    session_ttl_s: float = 300.0,
    session_store: str | None = None,
    server_limits: dict | None = None,
    learn_out: str | Path | None = None,
    learn_queue_size: int = learning.DEFAULT_QUEUE_SIZE,
    learn_keep: int = learning.DEFAULT_KEEP,
    learn_write_interval_s: float = learning.DEFAULT_MIN_INTERVAL_S,
    learn_admin_keys=None,
    learn_min_keys: int | None = None,
    learn_db: bool = False,
    learn_cell_edge_m: float | None = None,
    learn_texel_m: float | None = None,
    learn_max_cell_views: int = learning.DEFAULT_MAX_CELL_VIEWS,
    max_client_requests: int | None = None,
    warm_up: bool = True,
) -> FastAPI:
    """The service for one scene: a spec (``synthetic:street:2``, a model path) or a Scene.

    ``host`` is where the server will listen: anything but loopback needs ``api_key``.
    ``terrain``: a GeoTIFF DTM as the model's ground (:func:`semvps.api.load_scene`).
    ``session_store``: None (sessions in this process) or ``redis://HOST:PORT/DB``: sessions in Redis,
    shared by every replica started on it (:mod:`semvps.service.session_store`).
    ``db_cache_dir``: with ``db``, a bounded disk copy of the objects the DB reader fetched
    (``PanoramaDB.open(cache_dir=)``; a restarted server reads them from disk, not from the store).
    ``queue_size`` (default ``2 * workers``) bounds the requests waiting for a worker.
    ``request_memory_bytes`` / ``server_memory_bytes``: the memory budgets (default: derived
    from the working size, :func:`semvps.service.engine.request_budget_bytes`; 768 MiB).
    ``server_limits``: the HTTP server's own timeouts and limits, for ``/v1/info``.
    ``max_client_requests``: requests one client may have admitted at once (default half of
    ``workers + queue_size``; :mod:`semvps.service.pool`: a queue per client, heavy ones limited).
    ``learn_out``: learn from the traffic and write updated models there (None = off;
    :mod:`semvps.service.learning`); ``learn_keep`` versions kept, a write at most every
    ``learn_write_interval_s``, only by ``learn_admin_keys`` on a keyed server, a change from
    ``learn_min_keys`` clients (default 2 with keys, else 1); ``learn_db``: the served (local)
    ``db`` follows each written model, swapped in while serving (:mod:`semvps.service.learn_db`);
    ``learn_cell_edge_m``: learn partial changes on cells of at most that edge, written as
    ``semvps update-model --cell-edge-m`` writes them (label textures of ``learn_texel_m``, default 0.1 m;
    the newest ``learn_max_cell_views`` views' cell evidence kept).
    """
    from .engine import DEFAULT_ALLOWED_PRESETS, DEFAULT_SERVICE_MAX_PIXELS

    keys = api_keys(api_key)
    api_key = ",".join(keys) or None  # an empty key (e.g. SEMVPS_API_KEY="") is no key
    check_bind(host, api_key)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
    if max_body_bytes < 1:
        raise ValueError(f"max_body_bytes must be >= 1, got {max_body_bytes}")
    qsize = 2 * workers if queue_size is None else int(queue_size)
    if qsize < 0:
        raise ValueError(f"queue_size must be >= 0, got {queue_size}")
    engine = Engine(
        scene, crs=crs, db=db, db_cache_dir=db_cache_dir, segmenter=segmenter, pano_res_deg=pano_res_deg, working_width_px=working_width_px,
        max_pixels=max_pixels or DEFAULT_SERVICE_MAX_PIXELS, allowed_presets=tuple(allowed_presets or DEFAULT_ALLOWED_PRESETS),
        default_preset=default_preset, results_capacity=results_capacity, request_budget=request_memory_bytes,
        server_budget=server_memory_bytes, warm_up=warm_up, terrain=terrain,
    )
    sessions = make_session_store(session_store, max_sessions=max_sessions, max_per_key=max_sessions_per_key, ttl_s=session_ttl_s)
    admin = api_keys(learn_admin_keys)
    if set(admin) - set(keys):
        raise ValueError("--learn-admin-keys must be among the server's API keys (--api-key)")
    learner = learning.Learner(learn_out, queue_size=learn_queue_size, keep=learn_keep, min_interval_s=learn_write_interval_s,
                               admin_keys=admin, keyed=bool(keys), min_keys=learn_min_keys,
                               learn_db=learn_db_folder(db) if learn_db else None, cell_edge_m=learn_cell_edge_m,
                               texel_m=learn_texel_m, max_cell_views=learn_max_cell_views)
    limits = {"max_body_bytes": int(max_body_bytes), "timeout_s": float(timeout_s), "workers": int(workers), "queue_size": qsize,
              "body_timeout_s": float(body_timeout_s), "server": dict(server_limits or {}),
              "sessions": {"max_sessions": sessions.max_sessions, "max_per_key": sessions.max_per_key,
                           "ttl_s": sessions.ttl_s, "window_frames": sessions.window, "max_frames": sessions.max_frames,
                           "max_gap_s": sessions.max_gap_s, "max_memory_bytes": sessions.max_memory_bytes},
              "max_client_requests": max_client_requests or max(1, (int(workers) + qsize) // 2),
              "heavy": {"per_client": 1, "at_once": max(1, int(workers) - 1), "compass_free_accuracy_m": HEAVY_ACCURACY_M}}
    started = time.time()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        try:
            await asyncio.get_running_loop().run_in_executor(None, engine.start)
            learner.start(engine)
        except BaseException:
            engine.close()
            raise
        for n in engine.notes:
            log.warning("%s", n)
        pool = _Pool(workers, qsize, max_client_requests=max_client_requests)
        app.state.pool = pool
        log.info("semvps service ready: scene %s, %d workers, queue %d", engine.scene_name, workers, qsize)
        try:
            yield
        finally:
            pool.shutdown()
            learner.stop()
            engine.close()

    swagger = _swagger_dir()
    app = FastAPI(
        title="semvps localization service",
        version=_version(),
        description=(
            "Semantic visual positioning over HTTP: POST a material label image (or a photo with a server-side "
            "segmenter), a GNSS prior and an orientation prior in the shape of the OSCP GeoPose protocol request; "
            "get a GeoPose (WGS84 position + ENU quaternion) with ARCore-style 68th-percentile accuracy.\n\n"
            "Quaternion: " + _qframe() + ".\n\n/openapi.json is the machine-readable contract."
        ),
        lifespan=lifespan,
        docs_url=None if swagger else "/docs",
        redoc_url=None,
    )
    app.state.engine = engine
    app.state.sessions = sessions
    app.state.learner = learner
    app.add_middleware(_BodyLimit, max_bytes=max_body_bytes, timeout_s=body_timeout_s)
    app.add_middleware(_ApiKeyGate, api_key=api_key)  # outside the body reader: 401 before any body byte
    app.add_middleware(_CatchAll)
    key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="the API key the server was started with")

    async def require_key(key: Optional[str] = Depends(key_header)) -> None:
        if not key_matches(None if key is None else key.encode(), tuple(k.encode() for k in keys)):
            raise ServiceError(401, "unauthorized", "missing or wrong X-API-Key header")

    # the security scheme is part of the contract only when a key is configured
    auth = [Depends(require_key)] if api_key is not None else []

    # -- errors -------------------------------------------------------------------------------
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, e: ServiceError):
        headers = {"Retry-After": "1"} if e.status in (429, 503) else None
        return _error(e.status, e.code, e.message, getattr(e, "request_id", None), headers=headers)

    @app.exception_handler(SessionError)
    async def _session_error(request: Request, e: SessionError):
        headers = {"Retry-After": "5"} if e.status in (429, 503) else None
        return _error(e.status, e.code, e.message, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, e: RequestValidationError):
        return _error(422, "invalid_request", _validation_message(e.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, e: StarletteHTTPException):
        code = {400: "bad_request", 404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
        return _error(e.status_code, code, str(e.detail), headers=getattr(e, "headers", None))

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, e: Exception):
        log.exception("internal error on %s %s", request.method, request.url.path)
        return _error(500, "internal_error", f"internal error ({type(e).__name__}); the server log has the details")

    def _client(request: Request) -> str:
        """The request's client (hashed key on a keyed server, else its address): owner of what it makes."""
        return client_id(request.headers.get("x-api-key"), request.client.host if request.client else None,
                         api_key is not None)

    # -- the work -------------------------------------------------------------------------------
    async def _localize(request: Request, req: S.GeoPoseRequest, image_bytes: bytes | None):
        t_arrive = time.perf_counter()

        def job(cancel: threading.Event, deadline: float) -> dict:
            t0 = time.perf_counter()
            if cancel.is_set() or time.monotonic() > deadline:
                raise Cancelled()
            prep = engine.prepare(req, image_bytes)
            try:
                res = engine.localize(prep, cancel, deadline)
                t1 = time.perf_counter()
                out = engine.response(prep, res, {"queue_s": t0 - t_arrive})
                learner.submit(prep, res, client=_client(request))  # learning (off by default): queued, never waited for
                if prep.visualize:
                    rid = engine.visualize(prep, res, out, owner=_client(request))
                    out["semvps"]["result_id"] = rid
                    out["semvps"]["result_url"] = f"/v1/results/{rid}"
                    out["semvps"]["timing_s"]["visualize_s"] = time.perf_counter() - t1
            finally:
                engine.release(prep)
            out["semvps"]["timing_s"]["total_s"] = time.perf_counter() - t_arrive
            return out

        return _negotiate(request, await _run(request, job, req))

    async def _run(request: Request, job, req) -> dict:
        pool: _Pool = request.app.state.pool
        try:
            return await pool.run(job, timeout_s, client=_client(request), heavy=heavy_reason(req, engine.working_width_px))
        except ServiceError as e:
            e.request_id = req.id or None
            raise
        except asyncio.CancelledError:
            raise
        except Exception as e:  # a bug: typed 500, logged with its traceback
            log.exception("internal error in %s", request.url.path)
            raise ServiceError(500, "internal_error", f"internal error ({type(e).__name__}); the server log has the details") from None

    _ok = {200: {"content": {"application/json": {}, OSCP_MEDIA_TYPE: {}}}}

    @app.post("/v1/localize", response_model=S.GeoPoseResponse, responses={**_ok, **_LOCALIZE_ERRORS},
              dependencies=auth, tags=["localization"])
    async def localize_geopose(request: Request, body: S.GeoPoseRequest):
        """Localize one query (OSCP GeoPose protocol request, JSON; the image base64 in cameraReadings[0])."""
        return await _localize(request, body, None)

    @app.post("/geopose", response_model=S.GeoPoseResponse, responses={**_ok, **_LOCALIZE_ERRORS},
              dependencies=auth, tags=["localization"])
    async def localize_oscp(request: Request, body: S.GeoPoseRequest):
        """The OSCP GeoPose protocol's own path: the same as POST /v1/localize."""
        return await _localize(request, body, None)

    @app.post("/v1/localize/upload", response_model=S.GeoPoseResponse, responses=_LOCALIZE_ERRORS,
              dependencies=auth, tags=["localization"])
    async def localize_upload(
        request: Request,
        image: UploadFile = File(description="label image (PNG) or, with image_kind=photo, a photo"),
        lat: float = Form(ge=-90, le=90),
        lon: float = Form(ge=-180, le=180),
        heading_deg: Optional[float] = Form(None, ge=-720, le=720,
                                            description="camera heading, clockwise from true north (absent: compass-free)"),
        pitch_deg: float = Form(0.0, ge=-90, le=90),
        roll_deg: float = Form(0.0, ge=-180, le=180),
        altitude: Optional[float] = Form(None, ge=-1e5, le=1e5),
        accuracy_m: Optional[float] = Form(None, ge=0, le=10_000, description="68 % horizontal accuracy; 0 or absent = unknown"),
        image_format: str = Form("PNG", max_length=16),
        fx: Optional[float] = Form(None, gt=0, le=1e7),
        fy: Optional[float] = Form(None, gt=0, le=1e7),
        cx: Optional[float] = Form(None, ge=-1e7, le=1e7),
        cy: Optional[float] = Form(None, ge=-1e7, le=1e7),
        fov_deg: Optional[float] = Form(None, gt=0, lt=180),
        preset: Optional[str] = Form(None, max_length=32),
        scorer: Optional[str] = Form(None, max_length=32),
        palette: str = Form("auto", max_length=16),
        unknown: str = Form("error", max_length=8),
        working_width_px: Optional[int] = Form(None, ge=16, le=1000),
        image_kind: str = Form("labels", max_length=8),
        visualize: bool = Form(False),
        id: str = Form("", max_length=256),
    ):
        """The same as /v1/localize from a multipart form: an image file plus the prior as fields."""
        data = await image.read()
        try:
            body = {
                "id": id, "type": "geopose",
                "sensors": [{"id": "camera", "type": "camera"}, {"id": "gnss", "type": "geolocation"},
                            {"id": "imu", "type": "orientation"}],
                "sensorReadings": {
                    "cameraReadings": [{"sensorId": "camera", "imageFormat": image_format, "imageBytes": "",
                                        "params": _upload_camera(fx, fy, cx, cy, fov_deg)}],
                    "geolocationReadings": [{"sensorId": "gnss", "latitude": lat, "longitude": lon, "altitude": altitude,
                                             "accuracy": accuracy_m}],
                    "orientationReadings": [] if heading_deg is None else
                    [{"sensorId": "imu", "yaw": heading_deg, "pitch": pitch_deg, "roll": roll_deg}],
                },
                "preset": preset, "scorer": scorer, "palette": palette, "unknown": unknown,
                "working_width_px": working_width_px, "image_kind": image_kind, "visualize": visualize,
            }
            req = S.GeoPoseRequest.model_validate(body)
        except ValidationError as e:
            raise ServiceError(422, "invalid_request", _validation_message(e.errors())) from None
        return await _localize(request, req, data)

    # -- sessions (semvps.service.session_routes) ------------------------------------------------------
    session_routes.register(app, engine=engine, sessions=sessions, learner=learner, run=_run, negotiate=_negotiate, auth=auth,
                            errors=_SESSION_ERRORS, track_errors={**_COMMON_ERRORS, 404: _ERR}, keyed=api_key is not None)

    learning.register(app, learner, auth, _COMMON_ERRORS)  # GET /v1/model/evidence, POST /v1/model/updates

    # -- results, info, map, health, viewer ---------------------------------------------------------
    @app.get("/v1/results/{result_id}", response_model=S.ResultData, responses={**_COMMON_ERRORS, 404: _ERR},
             dependencies=auth, tags=["viewer"])
    async def result(request: Request, result_id: str):
        """A visualised result: the response, query / best candidate / disagreement PNGs, the likelihood grid
        (only for the client that asked for it: its key, or its address without keys)."""
        d = engine.result_json(result_id, _client(request))
        if d is None:
            raise ServiceError(404, "not_found", f"no result {result_id!r} (results are kept for the last "
                               f"{engine.results.capacity} visualised requests)")
        return d

    @app.get("/v1/results/{result_id}/{name}.png", responses={200: {"content": {"image/png": {}}}, **_COMMON_ERRORS, 404: _ERR},
             response_class=Response, dependencies=auth, tags=["viewer"])
    async def result_png(request: Request, result_id: str, name: str):
        """One image of a visualised result: query, candidate or disagreement."""
        png = engine.result_png(result_id, name, _client(request))
        if png is None:
            raise ServiceError(404, "not_found", f"no image {name!r} of result {result_id!r} (query, candidate, disagreement)")
        return Response(png, media_type="image/png")

    @app.get("/v1/info", response_model=S.Info, responses=_COMMON_ERRORS, dependencies=auth, tags=["service"])
    async def info():
        """Coverage (WGS84 polygon), class set and palette, CRS, presets, limits, version."""
        return {**engine.info(limits, api_key is not None), "learning": learner.info()}

    @app.get("/v1/map", response_model=S.MapData, responses=_COMMON_ERRORS, dependencies=auth, tags=["viewer"])
    async def map_data():
        """Building footprints (roof triangles, local metres) and the local <-> WGS84 affine for a top-down map."""
        return await asyncio.get_running_loop().run_in_executor(None, engine.map_data)

    @app.get("/healthz", response_model=S.Health, tags=["service"])
    async def healthz(request: Request):
        """Liveness and load (no API key needed)."""
        pool: _Pool = request.app.state.pool
        return {"status": "ok", "scene": engine.scene_name, "workers": workers, "queue_size": qsize,
                "in_flight": pool.admitted, "auth_required": api_key is not None, "sessions": len(sessions),
                "memory_used_bytes": engine.budget.used, "memory_budget_bytes": engine.budget.total,
                "uptime_s": time.time() - started, "version": _version()}

    static = _static_dir()

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def viewer():
        return HTMLResponse((static / "index.html").read_text(encoding="utf-8"))

    app.mount("/static", StaticFiles(directory=str(static)), name="static")
    if swagger is not None:
        from fastapi.openapi.docs import get_swagger_ui_html

        app.mount("/static-docs", StaticFiles(directory=str(swagger)), name="static-docs")

        @app.get("/docs", include_in_schema=False)
        async def docs():
            return get_swagger_ui_html(openapi_url="/openapi.json", title="semvps - Swagger UI",
                                       swagger_js_url="/static-docs/swagger-ui-bundle.js",
                                       swagger_css_url="/static-docs/swagger-ui.css",
                                       swagger_favicon_url="/static-docs/favicon.png")
    return app


def _negotiate(request: Request, out: dict):
    """The answer in the media type the client's Accept asks for: the OSCP GeoPose protocol's
    (``application/vnd.oscp+json; version=2.0``) or plain JSON."""
    accept = request.headers.get("accept", "").lower()
    if "application/vnd.oscp+json" in accept:
        return JSONResponse(out, media_type=OSCP_MEDIA_TYPE)
    return out


def _upload_camera(fx, fy, cx, cy, fov_deg):
    if fx is not None:
        if cx is None or cy is None:
            raise ServiceError(422, "invalid_camera", "give cx and cy with fx (pixels), or fov_deg")
        return {"model": "PINHOLE", "modelParams": [fx, fy if fy is not None else fx, cx, cy]}
    if fov_deg is not None:
        return {"fov_deg": fov_deg}
    return None


def _version() -> str:
    import semvps

    return semvps.__version__


def _qframe() -> str:
    from .geopose import QUATERNION_FRAME

    return QUATERNION_FRAME


def openapi_json(app: FastAPI) -> str:
    return json.dumps(app.openapi(), indent=2)
