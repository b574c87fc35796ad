"""What the routes share: the ``WebServer`` of the request, the token and same-origin checks, the
rate limits, and the path patterns."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, Request
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.validation import quote

NAME = r"^[A-Za-z0-9_-]{1,40}$"
RUN_ID = r"^[A-Za-z0-9_.:-]{1,120}$"


class Unauthorised(Exception):
    pass


class RateLimited(Exception):
    def __init__(self, what: str, retry_after: float):
        self.what = what
        self.retry_after = retry_after


def get_web(request: Request) -> Any:
    """The ``agent.web.server.WebServer`` this app belongs to."""
    return request.app.state.web


Web = Annotated[Any, Depends(get_web)]


def require_token(request: Request) -> None:
    if not get_web(request).authorised(request):
        raise Unauthorised()


def same_origin(request: Request) -> None:
    """Refuse state changes from another site's page (the cookie is SameSite too; belt and braces)."""
    origin = request.headers.get("origin")
    if origin is not None:  # "null" (a sandboxed frame, a file: page) is another site too
        host = origin.split("://", 1)[-1] if "://" in origin else None
        if host is None or host != request.headers.get("host"):
            raise StarletteHTTPException(403, f"cross-origin request from {quote(origin)} refused")


def limit(bucket: str, what: str) -> Any:
    def check(request: Request) -> None:
        wait = getattr(get_web(request), bucket).take()  # looked up per request: the limiter can be swapped
        if wait:
            raise RateLimited(what, wait)

    return check


auth = [Depends(require_token)]
write = [Depends(require_token), Depends(same_origin)]
trigger_limit = Depends(limit("trigger_limit", "trigger"))
motion_limit = Depends(limit("motion_limit", "motion"))
