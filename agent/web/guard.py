"""The ASGI guard in front of every route: request body limits and security headers.

FastAPI's own ``max_body_size`` only counts bytes. A phone-page agent on a field LAN also needs what it
does not do: a deadline for the whole body (a client that announces 60 KB and sends one byte a minute
holds nothing), refusing chunked bodies without a length, and the JSON nesting checked before any
parser sees it (Python's json hits its recursion limit: a 500). So this one plain ASGI guard (no
per-chunk cost on the long streams) is the body limit, and the only one.
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi.responses import JSONResponse

from agent.validation import MAX_JSON_DEPTH, json_depth

MAX_BODY_BYTES = 64 * 1024  # every command fits in a few hundred bytes
BODY_DEADLINE_S = 5.0  # the whole body must arrive by then (a lying Content-Length holds nothing)
SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
    "script-src 'self'; connect-src 'self'; frame-ancestors 'none'",
    "Cache-Control": "no-store",
}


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
