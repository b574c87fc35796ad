"""The page, its static files, the API reference, and the two open endpoints (health, pairing)."""

from __future__ import annotations

from importlib import resources
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.web.auth import COOKIE, token_matches
from agent.web.routes.deps import RateLimited, Unauthorised, Web, auth, require_token, same_origin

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

router = APIRouter()


class PairBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    token: str = Field(min_length=1, max_length=200)


def static(name: str) -> Response:
    data = resources.files("agent.web").joinpath("static", name).read_bytes()
    return Response(data, media_type=STATIC_FILES[name])


@router.get("/", include_in_schema=False)
def index(request: Request, web: Web) -> Response:
    if not web.authorised(request):
        return HTMLResponse(
            "<!doctype html><meta name=viewport content='width=device-width'>"
            "<h1>PhenoRig</h1><p>Not paired: open the pairing link (or scan the QR code) "
            "shown on the agent's console.</p>",
            status_code=401,
        )
    return static("index.html")


@router.get("/pair", include_in_schema=False)
def pair_page() -> Response:
    return static("pair.html")  # reads the token from the URL fragment; holds no secret itself


@router.get("/static/{name}", include_in_schema=False)
def static_file(name: str, request: Request) -> Response:
    if name not in PUBLIC_STATIC:
        require_token(request)
    if name not in STATIC_FILES:
        raise StarletteHTTPException(404, f"no static file {name!r}")
    return static(name)


@router.get("/api/openapi.json", include_in_schema=False, dependencies=auth)
def openapi_schema(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/api/docs", include_in_schema=False, dependencies=auth)
def docs() -> Response:
    return static("docs.html")


@router.get("/api/health", tags=["open"], summary="Liveness check (no token needed)")
def health(web: Web) -> dict[str, Any]:
    return {"ok": True, "rig": web.agent.config.rig.id}


@router.post("/api/pair", tags=["open"], summary="Exchange the pairing token for a session cookie")
def pair(body: PairBody, request: Request, web: Web) -> Response:
    same_origin(request)
    wait = web.pair_limit.take()
    if wait:
        raise RateLimited("pairing", wait)
    if not token_matches(web.token, body.token):
        raise Unauthorised()
    web.pair_limit.tokens = web.pair_limit.capacity  # a right token does not count as an attempt
    response = JSONResponse({"ok": True, "rig": web.agent.config.rig.id})
    response.set_cookie(
        COOKIE, web.token, max_age=365 * 86400, httponly=True, samesite="strict", secure=web.tls, path="/"
    )
    return response
