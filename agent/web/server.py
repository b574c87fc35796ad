"""The HTTP server of the phone page: FastAPI on uvicorn, in a background thread of the agent.

Every endpoint calls the same command layer as the Zenoh queryables (``agent.commands``), with the same
pydantic models as request bodies, so validation and limits are stated once and show up in the OpenAPI
schema (``/api/openapi.json``; a self-contained reference page at ``/api/docs``). Errors of the one
hierarchy map to HTTP statuses in ``http_status``; an unexpected exception is logged and answered 500.

Pushed updates: ``/api/events`` is a Server-Sent Events stream (status every status period, run events,
frame metadata); previews are MJPEG (``multipart/x-mixed-replace``), which an ``<img>`` plays natively.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
from collections.abc import AsyncIterator
from importlib import resources
from typing import Annotated, Any

import structlog
import uvicorn
from fastapi import Body, Depends, FastAPI, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.commands import (
    AbortArgs,
    CameraSettingsValues,
    MoveTarget,
    ResendArgs,
    ScheduleToggle,
    StartArgs,
    TriggerArgs,
)
from agent.device_commands import add_routes as add_device_command_routes
from agent.drivers.base import Role
from agent.errors import (
    ArgumentError,
    BusError,
    CommandError,
    ConfigError,
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceTimeout,
    DeviceUnavailable,
    LimitError,
    PhenoRigError,
    PlanError,
    RunStateError,
    SpoolFull,
    StorageError,
)
from agent.validation import MAX_JSON_DEPTH, describe, json_depth, json_safe_errors, quote
from agent.web.auth import (
    COOKIE,
    RateLimiter,
    load_or_create_token,
    print_pairing,
    reachable_host,
    token_matches,
    token_path,
)
from agent.web.live import LiveHub, Picture

log = structlog.get_logger("phenorig.web")

NAME = r"^[A-Za-z0-9_-]{1,40}$"
MAX_BODY_BYTES = 64 * 1024  # every command fits in a few hundred bytes
BODY_DEADLINE_S = 5.0  # the whole body must arrive by then (a lying Content-Length holds nothing)
SSE_MIN_INTERVAL_S = 0.2  # per camera / for steps: a 30 fps stream must not mean 60 messages/s per phone
RUN_ID = r"^[A-Za-z0-9_.:-]{1,120}$"
STATIC_FILES = {
    "app.js": "text/javascript",
    "app.css": "text/css",
    "index.html": "text/html",
    "pair.html": "text/html",
    "pair.js": "text/javascript",
    "docs.html": "text/html",
    "docs.js": "text/javascript",
}
PUBLIC_STATIC = {"pair.js", "app.css"}  # what the pairing page needs before it has the token
SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
    "script-src 'self'; connect-src 'self'; frame-ancestors 'none'",
    "Cache-Control": "no-store",
}


def http_status(exc: BaseException) -> int:
    """HTTP status for an error of the one hierarchy (most specific first)."""
    if isinstance(exc, RunStateError):
        return 409
    if isinstance(exc, (LimitError, ArgumentError)):
        return 422
    if isinstance(exc, DeviceRejected):
        return 400
    if isinstance(exc, DeviceTimeout):
        return 504
    if isinstance(exc, (DeviceDisconnected, DeviceUnavailable)):
        return 503
    if isinstance(exc, DeviceError):
        return 502
    if isinstance(exc, (CommandError, PlanError, ConfigError)):
        return 400
    if isinstance(exc, SpoolFull):
        return 507
    if isinstance(exc, (BusError, StorageError)):
        return 503
    return 500


def error_body(exc: BaseException) -> dict[str, Any]:
    body: dict[str, Any] = {"ok": False, "error": type(exc).__name__, "message": str(exc)}
    if isinstance(exc, DeviceError):
        body["device"] = exc.device
    return body


class GuardMiddleware:
    """Plain ASGI (no per-chunk cost on the long streams): body size limits and security headers."""

    def __init__(self, app: Any):
        self.app = app
        self.headers = [(k.lower().encode(), v.encode()) for k, v in SECURITY_HEADERS.items()]

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_headers = dict(scope["headers"])
        length = request_headers.get(b"content-length")
        refusal = None
        if length is None and b"chunked" in request_headers.get(b"transfer-encoding", b"").lower():
            refusal = (411, "request bodies need a Content-Length")
        elif length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            refusal = (413, f"request body over {MAX_BODY_BYTES} bytes")
        if refusal is None and length not in (None, b"0"):
            body, refusal = await self._read_body(receive)
            if refusal is None:
                receive = _replay(body, receive)
        if refusal is not None:
            response = JSONResponse(
                {"ok": False, "error": "HTTPError", "message": refusal[1]},
                status_code=refusal[0],
                headers={"Connection": "close"},
            )
            await response(scope, receive, self._with_headers(send))
            return
        await self.app(scope, receive, self._with_headers(send))

    @staticmethod
    async def _read_body(receive: Any) -> tuple[bytes, tuple[int, str] | None]:
        """The whole body within ``BODY_DEADLINE_S``, and its JSON nesting checked before any parser
        sees it (Python's json would hit its recursion limit: a 500)."""
        chunks: list[bytes] = []
        loop = asyncio.get_running_loop()
        deadline = loop.time() + BODY_DEADLINE_S
        while True:
            try:
                message = await asyncio.wait_for(receive(), timeout=max(0.0, deadline - loop.time()))
            except TimeoutError:
                return b"", (408, f"request body not received within {BODY_DEADLINE_S:g} s")
            if message["type"] == "http.disconnect":
                return b"", (400, "client went away before sending the body")
            chunks.append(message.get("body", b""))
            if sum(map(len, chunks)) > MAX_BODY_BYTES:
                return b"", (413, f"request body over {MAX_BODY_BYTES} bytes")
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if json_depth(body) > MAX_JSON_DEPTH:
            return b"", (422, f"request body nested deeper than {MAX_JSON_DEPTH} levels")
        return body, None

    def _with_headers(self, send: Any) -> Any:
        async def wrapped(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    (k, v) for k, v in self.headers if k not in present
                ]
            await send(message)

        return wrapped


def _replay(body: bytes, receive: Any) -> Any:
    """A ``receive`` that gives the already read body once, then waits on the real one (disconnects)."""
    pending = [{"type": "http.request", "body": body, "more_body": False}]

    async def replayed() -> dict[str, Any]:
        return pending.pop() if pending else await receive()

    return replayed


class PairBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    token: str = Field(min_length=1, max_length=200)


class WebServer:
    """The phone page server. ``start()`` returns once it listens; ``url`` is its base address."""

    def __init__(self, agent: Any):
        self.agent = agent
        self.config = agent.config.web
        self.token_file = token_path(agent.config)
        self.token, created = load_or_create_token(self.token_file)
        self.hub = LiveHub(agent)
        self.trigger_limit = RateLimiter(self.config.trigger_rate_per_min)
        self.motion_limit = RateLimiter(self.config.motion_rate_per_min)
        self.pair_limit = RateLimiter(10, burst=5)  # pairing attempts (wrong tokens), per minute
        self.app = build_app(self)
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._print_pairing = created
        self.port: int | None = None
        self.tls = self.config.tls_cert is not None and self.config.tls_key is not None

    @property
    def url(self) -> str:
        scheme = "https" if self.tls else "http"
        host = reachable_host(self.config.host)
        if ":" in host:
            host = f"[{host}]"
        return f"{scheme}://{host}:{self.port}"

    @property
    def pairing_url(self) -> str:
        return f"{self.url}/pair#token={self.token}"

    def start(self) -> None:
        try:
            self._start()
        except Exception:
            if self._print_pairing:  # a secret nobody was shown is useless: make the next start show one
                self.token_file.unlink(missing_ok=True)
            raise

    def _start(self) -> None:
        source = self.agent.config.source
        # a tls_cert without tls_key is refused with the rig file (agent.config); the files are checked
        # again here because they can vanish between `check` and the start
        for key in ("tls_cert", "tls_key"):
            path = getattr(self.config, key)
            if path is not None and not path.expanduser().is_file():
                raise ConfigError(source, [(f"web.{key}", f"no such file {path}")])
        family = socket.AF_INET6 if ":" in self.config.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.config.host, self.config.port))
        except OSError as exc:
            sock.close()
            raise BusError(
                f"web server cannot listen on {self.config.host}:{self.config.port}: {exc.strerror}"
            ) from exc
        self.port = sock.getsockname()[1]
        uv_config = uvicorn.Config(
            self.app,
            log_level="warning",
            access_log=False,
            lifespan="on",
            timeout_graceful_shutdown=2,
            ssl_certfile=str(self.config.tls_cert.expanduser()) if self.tls else None,
            ssl_keyfile=str(self.config.tls_key.expanduser()) if self.tls else None,
            server_header=False,
        )
        self._server = uvicorn.Server(uv_config)
        self.hub.start()
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [sock]}, name="web", daemon=True
        )
        self._thread.start()
        self._sock = sock
        deadline = time.monotonic() + 10.0
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise BusError(
                    f"web server did not start on {self.config.host}:{self.port} "
                    f"(TLS certificate or key unreadable?)"
                )
            time.sleep(0.01)
        log.info("web server listening", url=self.url, token_file=str(self.token_file), tls=self.tls)
        if self._print_pairing:
            print_pairing(self.pairing_url)
            self._print_pairing = False

    def stop(self) -> None:
        self.hub.stop()  # ends the open streams first, so the server can close promptly
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(5.0)
        sock = getattr(self, "_sock", None)
        if sock is not None:
            sock.close()

    # -- helpers for the endpoints ------------------------------------------------------------
    def call(self, command: str, args: dict[str, Any]) -> Any:
        return self.agent.router(command, args)

    def authorised(self, request: Request) -> bool:
        header = request.headers.get("authorization", "")
        if header[:7].lower() == "bearer ":
            return token_matches(self.token, header[7:].strip())
        return token_matches(self.token, request.cookies.get(COOKIE))


class Unauthorised(Exception):
    pass


class RateLimited(Exception):
    def __init__(self, what: str, retry_after: float):
        self.what = what
        self.retry_after = retry_after


def build_app(web: WebServer) -> FastAPI:
    agent = web.agent

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loop = asyncio.get_running_loop()
        web.hub.messages.loop = loop
        web.hub.pictures.loop = loop
        yield

    app = FastAPI(
        title="PhenoRig agent",
        version="1",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        description="Control of one PhenoRig rig: status, runs, cameras, motion, previews. Every "
        "endpoint but `/api/health` needs the rig's token: the cookie set by `/api/pair` "
        "or `Authorization: Bearer <token>`.",
    )

    def require_token(request: Request) -> None:
        if not web.authorised(request):
            raise Unauthorised()

    def same_origin(request: Request) -> None:
        """Refuse state changes from another site's page (the cookie is SameSite too; belt and braces)."""
        origin = request.headers.get("origin")
        if origin is not None:  # "null" (a sandboxed frame, a file: page) is another site too
            host = origin.split("://", 1)[-1] if "://" in origin else None
            if host is None or host != request.headers.get("host"):
                raise StarletteHTTPException(403, f"cross-origin request from {quote(origin)} refused")

    def limit(bucket: str, what: str) -> Any:
        def check() -> None:
            wait = getattr(web, bucket).take()  # looked up per request: the limiter can be swapped
            if wait:
                raise RateLimited(what, wait)

        return check

    app.add_middleware(GuardMiddleware)
    auth = [Depends(require_token)]
    write = [Depends(require_token), Depends(same_origin)]
    trigger_limit = Depends(limit("trigger_limit", "trigger"))
    motion_limit = Depends(limit("motion_limit", "motion"))

    # -- errors -------------------------------------------------------------------------------
    @app.exception_handler(PhenoRigError)
    async def on_error(request: Request, exc: PhenoRigError) -> JSONResponse:
        status = http_status(exc)
        if status >= 500:
            log.warning("request failed", path=request.url.path, status=status, error=str(exc))
        return JSONResponse(error_body(exc), status_code=status)

    @app.exception_handler(Unauthorised)
    async def on_unauthorised(request: Request, exc: Unauthorised) -> Response:
        body = {
            "ok": False,
            "error": "Unauthorised",
            "message": "this rig needs its token: open the pairing link shown on the agent's console",
        }
        return JSONResponse(body, status_code=401, headers={"WWW-Authenticate": "Bearer"})

    @app.exception_handler(RateLimited)
    async def on_rate_limited(request: Request, exc: RateLimited) -> JSONResponse:
        retry = max(1, round(exc.retry_after + 0.499))
        body = {
            "ok": False,
            "error": "RateLimited",
            "message": f"too many {exc.what} requests; try again in {retry} s",
        }
        return JSONResponse(body, status_code=429, headers={"Retry-After": str(retry)})

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        """The same category and wording as a bad command over Zenoh (``ArgumentError``)."""
        errors = exc.errors()
        body = {
            "ok": False,
            "error": "ArgumentError",
            "message": describe(errors, unknown="unknown argument"),
            "details": json_safe_errors(errors),
        }
        return JSONResponse(body, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(
            {"ok": False, "error": "HTTPError", "message": str(exc.detail)},
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def on_bug(request: Request, exc: Exception) -> JSONResponse:
        log.error("internal error", path=request.url.path, error=repr(exc), exc_info=exc)
        return JSONResponse({"ok": False, "error": "InternalError", "message": str(exc)}, status_code=500)

    # -- pages --------------------------------------------------------------------------------
    def static(name: str) -> Response:
        data = resources.files("agent.web").joinpath("static", name).read_bytes()
        return Response(data, media_type=STATIC_FILES[name])

    @app.get("/", include_in_schema=False)
    def index(request: Request) -> Response:
        if not web.authorised(request):
            return HTMLResponse(
                "<!doctype html><meta name=viewport content='width=device-width'>"
                "<h1>PhenoRig</h1><p>Not paired: open the pairing link (or scan the QR code) "
                "shown on the agent's console.</p>",
                status_code=401,
            )
        return static("index.html")

    @app.get("/pair", include_in_schema=False)
    def pair_page() -> Response:
        return static("pair.html")  # reads the token from the URL fragment; holds no secret itself

    @app.get("/static/{name}", include_in_schema=False)
    def static_file(name: str, request: Request) -> Response:
        if name not in PUBLIC_STATIC:
            require_token(request)
        if name not in STATIC_FILES:
            raise StarletteHTTPException(404, f"no static file {name!r}")
        return static(name)

    @app.get("/api/openapi.json", include_in_schema=False, dependencies=auth)
    def openapi_schema() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/api/docs", include_in_schema=False, dependencies=auth)
    def docs() -> Response:
        return static("docs.html")

    # -- open endpoints -----------------------------------------------------------------------
    @app.get("/api/health", tags=["open"], summary="Liveness check (no token needed)")
    def health() -> dict[str, Any]:
        return {"ok": True, "rig": agent.config.rig.id}

    @app.post("/api/pair", tags=["open"], summary="Exchange the pairing token for a session cookie")
    def pair(body: PairBody, request: Request) -> Response:
        same_origin(request)
        wait = web.pair_limit.take()
        if wait:
            raise RateLimited("pairing", wait)
        if not token_matches(web.token, body.token):
            raise Unauthorised()
        web.pair_limit.tokens = web.pair_limit.capacity  # a right token does not count as an attempt
        response = JSONResponse({"ok": True, "rig": agent.config.rig.id})
        response.set_cookie(
            COOKIE, web.token, max_age=365 * 86400, httponly=True, samesite="strict", secure=web.tls, path="/"
        )
        return response

    # -- status -------------------------------------------------------------------------------
    @app.get("/api/status", tags=["status"], dependencies=auth, summary="Rig state, devices, current run")
    def status() -> dict[str, Any]:
        return web.call("status", {})

    @app.get("/api/plans", tags=["runs"], dependencies=auth, summary="Plans of the rig file, with parameters")
    def plans() -> dict[str, Any]:
        return web.call("plans", {})

    @app.get("/api/events/recent", tags=["status"], dependencies=auth, summary="Recent run events")
    def recent_events(limit: Annotated[int, Query(ge=1, le=200)] = 50) -> list[dict[str, Any]]:
        return web.call("events", {"limit": limit})

    @app.get(
        "/api/frames",
        tags=["status"],
        dependencies=auth,
        summary="Metadata of the last frame of each camera and the thumbnail list",
    )
    def frames() -> dict[str, Any]:
        return web.hub.snapshot()

    @app.get(
        "/api/thumbnails/{thumb_id}.jpg",
        tags=["status"],
        dependencies=auth,
        response_class=Response,
        responses={200: {"content": {"image/jpeg": {}}}},
    )
    def thumbnail(thumb_id: Annotated[int, Path(ge=1, le=2**62)]) -> Response:
        pic = web.hub.thumbnail(thumb_id)
        if pic is not None:
            return Response(pic.jpeg, media_type="image/jpeg")
        raise StarletteHTTPException(404, f"thumbnail {thumb_id} is no longer kept")

    # -- runs ---------------------------------------------------------------------------------
    @app.post("/api/runs", tags=["runs"], dependencies=write, summary="Start a plan (with parameters)")
    def start(body: StartArgs) -> dict[str, Any]:
        return web.call("start", body.model_dump())

    @app.get("/api/runs/current", tags=["runs"], dependencies=auth, summary="Manifest of the current run")
    def current_run() -> dict[str, Any]:
        try:
            return web.call("run_info", {})
        except (CommandError, RunStateError) as exc:  # no run yet, or not known: nothing to show
            raise StarletteHTTPException(404, str(exc)) from None

    @app.get("/api/runs/{run_id}", tags=["runs"], dependencies=auth, summary="Manifest of a run")
    def run_info(run_id: Annotated[str, Path(pattern=RUN_ID)]) -> dict[str, Any]:
        try:
            return web.call("run_info", {"run_id": run_id})
        except CommandError as exc:
            raise StarletteHTTPException(404, str(exc)) from None

    @app.post("/api/run/pause", tags=["runs"], dependencies=write, summary="Pause at the next checkpoint")
    def pause() -> dict[str, Any]:
        return web.call("pause", {})

    @app.post("/api/run/resume", tags=["runs"], dependencies=write)
    def resume() -> dict[str, Any]:
        return web.call("resume", {})

    @app.post("/api/run/abort", tags=["runs"], dependencies=write, summary="Abort now; motion stops")
    def abort(body: Annotated[AbortArgs | None, Body()] = None) -> dict[str, Any]:
        return web.call("abort", (body or AbortArgs()).model_dump())

    @app.post("/api/resend", tags=["runs"], dependencies=write, summary="Publish unacknowledged frames again")
    def resend(body: Annotated[ResendArgs | None, Body()] = None) -> dict[str, Any]:
        return web.call("resend", (body or ResendArgs()).model_dump())

    @app.put(
        "/api/schedules/{name}",
        tags=["runs"],
        dependencies=write,
        summary="Turn a schedule on or off (kept across reboots)",
    )
    def schedule(name: str, body: Annotated[ScheduleToggle, Body()]) -> dict[str, Any]:
        return web.call("schedule", {"name": name, "active": body.active})

    # -- cameras ------------------------------------------------------------------------------
    @app.get("/api/cameras", tags=["cameras"], dependencies=auth, summary="Cameras and their settings")
    def cameras() -> dict[str, Any]:
        return {
            name: web.call("camera_settings", {"camera": name})
            for name in agent.config.devices_with_role(Role.CAMERA)
        }

    @app.get("/api/cameras/{camera}/settings", tags=["cameras"], dependencies=auth)
    def camera_settings(camera: Annotated[str, Path(pattern=NAME)]) -> dict[str, Any]:
        return web.call("camera_settings", {"camera": camera})

    @app.put(
        "/api/cameras/{camera}/settings",
        tags=["cameras"],
        dependencies=write,
        summary="Apply settings live (from the next frame)",
    )
    def set_camera_settings(
        camera: Annotated[str, Path(pattern=NAME)], body: CameraSettingsValues
    ) -> dict[str, Any]:
        return web.call("camera_settings", {"camera": camera, **body.model_dump(exclude_none=True)})

    @app.post(
        "/api/trigger",
        tags=["cameras"],
        dependencies=[*write, trigger_limit],
        summary="A test capture (previewed, not recorded); rate-limited",
    )
    def trigger(body: Annotated[TriggerArgs | None, Body()] = None) -> dict[str, Any]:
        return web.call("trigger", (body or TriggerArgs()).model_dump())

    @app.get(
        "/api/cameras/{camera}/latest.jpg",
        tags=["cameras"],
        dependencies=auth,
        response_class=Response,
        responses={200: {"content": {"image/jpeg": {}}}},
        summary="The latest preview picture",
    )
    def latest(camera: Annotated[str, Path(pattern=NAME)]) -> Response:
        known_camera(camera)
        pic = web.hub.latest.get(camera)
        if pic is None:
            raise StarletteHTTPException(404, f"no preview of {camera} yet")
        return Response(pic.jpeg, media_type="image/jpeg", headers=picture_headers(pic))

    @app.get(
        "/api/cameras/{camera}/preview.mjpg",
        tags=["cameras"],
        dependencies=auth,
        response_class=StreamingResponse,
        responses={200: {"content": {"multipart/x-mixed-replace; boundary=frame": {}}}},
        summary="Live MJPEG preview (grabs at a low rate while idle; a run's own previews while running)",
    )
    async def preview(camera: Annotated[str, Path(pattern=NAME)]) -> StreamingResponse:
        known_camera(camera)
        return StreamingResponse(mjpeg(camera), media_type="multipart/x-mixed-replace; boundary=frame")

    def known_camera(camera: str) -> None:
        if camera not in agent.config.devices_with_role(Role.CAMERA):
            raise CommandError(
                f"no camera named {camera!r}; cameras: "
                f"{', '.join(agent.config.devices_with_role(Role.CAMERA)) or 'none'}"
            )

    def picture_headers(pic: Picture) -> dict[str, str]:
        headers = {"X-Picture-Id": str(pic.id), "X-Received-Ns": str(pic.received_ns)}
        if pic.meta.get("capture_ns"):
            headers["X-Capture-Ns"] = str(pic.meta["capture_ns"])
        return headers

    def part(pic: Picture) -> bytes:
        head = "".join(f"{k}: {v}\r\n" for k, v in picture_headers(pic).items())
        return (
            f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(pic.jpeg)}\r\n{head}\r\n".encode()
            + pic.jpeg
            + b"\r\n"
        )

    async def mjpeg(camera: str) -> AsyncIterator[bytes]:
        hub = web.hub
        queue = hub.pictures.subscribe()
        hub.watch(camera)
        try:
            sent = 0
            current = hub.latest.get(camera)
            if current is not None:
                sent = current.id
                yield part(current)
            while not hub.closed:
                try:
                    pic = await asyncio.wait_for(queue.get(), timeout=0.5)
                except TimeoutError:
                    continue
                if pic.camera == camera and pic.id > sent:
                    sent = pic.id
                    yield part(pic)
        finally:
            hub.unwatch(camera)
            hub.pictures.unsubscribe(queue)

    # -- motion -------------------------------------------------------------------------------
    @app.post(
        "/api/devices/{device}/move",
        tags=["motion"],
        dependencies=[*write, motion_limit],
        summary="Rotate a turntable or jog a stage, within its configured limits; rate-limited",
    )
    def move(device: Annotated[str, Path(pattern=NAME)], body: MoveTarget) -> dict[str, Any]:
        return web.call("move", {"device": device, **body.model_dump(exclude_none=True)})

    @app.post("/api/devices/{device}/home", tags=["motion"], dependencies=[*write, motion_limit])
    def home(device: Annotated[str, Path(pattern=NAME)]) -> dict[str, Any]:
        return web.call("home", {"device": device})

    add_device_command_routes(app, web, [*write, motion_limit], COOKIE)  # the drivers' own commands

    # -- pushed updates -----------------------------------------------------------------------
    @app.get(
        "/api/events",
        tags=["status"],
        dependencies=auth,
        response_class=StreamingResponse,
        responses={200: {"content": {"text/event-stream": {}}}},
        summary="Server-Sent Events: status (every status period), event (run events), frame (metadata)",
    )
    async def events() -> StreamingResponse:
        return StreamingResponse(sse(), media_type="text/event-stream", headers={"X-Accel-Buffering": "no"})

    def sse_message(kind: str, data: Any) -> bytes:
        return f"event: {kind}\ndata: {json.dumps(data, default=str, separators=(',', ':'))}\n\n".encode()

    def coalesce_key(kind: str, data: Any) -> str | None:
        """Frames (per camera) and steps are sent at most every SSE_MIN_INTERVAL_S, the newest winning."""
        if kind == "frame":
            return f"frame:{data.get('camera')}"
        if kind == "event" and data.get("type") == "step":
            return "step"
        return None

    async def sse() -> AsyncIterator[bytes]:
        hub = web.hub
        queue = hub.messages.subscribe()
        period = agent.config.publish.status_period_s
        pending: dict[str, tuple[str, Any]] = {}  # coalesced messages waiting for their slot
        last_sent: dict[str, float] = {}
        try:
            yield b"retry: 2000\n\n"
            yield sse_message("status", await asyncio.to_thread(agent.status))
            next_status = time.monotonic() + period
            while not hub.closed:
                now = time.monotonic()
                for key in [k for k in pending if now - last_sent.get(k, 0.0) >= SSE_MIN_INTERVAL_S]:
                    last_sent[key] = now
                    yield sse_message(*pending.pop(key))
                wake = min([next_status, now + 0.5] + [last_sent[k] + SSE_MIN_INTERVAL_S for k in pending])
                try:
                    kind, data = await asyncio.wait_for(queue.get(), timeout=max(0.0, wake - now))
                except TimeoutError:
                    kind = data = None
                if kind is not None:
                    key = coalesce_key(kind, data)
                    now = time.monotonic()
                    if key is None:
                        for k in list(pending):  # keep the order: older coalesced messages go first
                            yield sse_message(*pending.pop(k))
                            last_sent[k] = now
                        yield sse_message(kind, data)
                        if kind == "event" and data.get("type") == "state":
                            next_status = 0.0  # a state change: send the new status right away
                    elif now - last_sent.get(key, 0.0) >= SSE_MIN_INTERVAL_S:
                        last_sent[key] = now
                        yield sse_message(kind, data)
                    else:
                        pending[key] = (kind, data)
                if time.monotonic() >= next_status:
                    # off the event loop: a real device's health() may talk to it over serial
                    yield sse_message("status", await asyncio.to_thread(agent.status))
                    next_status = time.monotonic() + period
        finally:
            hub.messages.unsubscribe(queue)

    return app
