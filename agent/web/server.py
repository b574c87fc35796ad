"""The HTTP server of the phone page: FastAPI on uvicorn, in a background thread of the agent.

Every endpoint calls the same command layer as the Zenoh queryables (``agent.commands``), with the same
pydantic models as request bodies, so validation and limits are stated once and show up in the OpenAPI
schema (``/api/openapi.json``; a self-contained reference page at ``/api/docs``). Errors of the one
hierarchy map to HTTP statuses in ``http_status``; an unexpected exception is logged and answered 500.
The routes are ``APIRouter`` modules in ``agent.web.routes``; ``agent.web.guard`` limits bodies.

Pushed updates: ``/api/events`` is a Server-Sent Events stream (status every status period, run events,
frame metadata); previews are MJPEG (``multipart/x-mixed-replace``), which an ``<img>`` plays natively.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections.abc import AsyncIterator
from typing import Any

import structlog
import uvicorn
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.device_commands import add_routes as add_device_command_routes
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
from agent.validation import describe, json_safe_errors
from agent.web.auth import (
    COOKIE,
    RateLimiter,
    load_or_create_token,
    print_pairing,
    reachable_host,
    token_matches,
    token_path,
)
from agent.web.guard import BODY_DEADLINE_S, MAX_BODY_BYTES, SECURITY_HEADERS, GuardMiddleware
from agent.web.live import LiveHub
from agent.web.routes import ROUTERS
from agent.web.routes.deps import RateLimited, Unauthorised, motion_limit, write
from agent.web.routes.events import SSE_MIN_INTERVAL_S

__all__ = ["BODY_DEADLINE_S", "MAX_BODY_BYTES", "SECURITY_HEADERS", "SSE_MIN_INTERVAL_S"]
__all__ += ["GuardMiddleware", "WebServer", "build_app", "error_body", "http_status"]

log = structlog.get_logger("phenorig.web")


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
        self._sock: socket.socket | None = None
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
        if self._sock is not None:
            self._sock.close()

    # -- helpers for the endpoints ------------------------------------------------------------
    def call(self, command: str, args: dict[str, Any]) -> Any:
        return self.agent.router(command, args)

    def authorised(self, request: Request) -> bool:
        header = request.headers.get("authorization", "")
        if header[:7].lower() == "bearer ":
            return token_matches(self.token, header[7:].strip())
        return token_matches(self.token, request.cookies.get(COOKIE))


def build_app(web: WebServer) -> FastAPI:
    """The FastAPI app: the guard, the error handlers, the route modules, the drivers' commands."""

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
    app.state.web = web
    app.add_middleware(GuardMiddleware)
    add_error_handlers(app)
    for router in ROUTERS:
        app.include_router(router)
    add_device_command_routes(app, web, [*write, motion_limit], COOKIE)  # the drivers' own commands
    return app


def add_error_handlers(app: FastAPI) -> None:
    """Every error as ``{ok: false, error, message}``: the one hierarchy by ``http_status``, bad
    requests as ``ArgumentError`` (the wording of the Zenoh door), a bug as a logged 500."""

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
