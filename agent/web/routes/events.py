"""``/api/events``: Server-Sent Events (FastAPI's ``EventSourceResponse``, which also sends keep-alive
comments): status every status period and at once after a state change, run events, frame metadata.
Frames and steps go through a ``Coalescer`` so a 30 fps stream is not 60 messages a second per phone."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter
from fastapi.sse import EventSourceResponse, ServerSentEvent

from agent.web.routes.deps import Web, auth

SSE_MIN_INTERVAL_S = 0.2  # per camera / for steps: a 30 fps stream must not mean 60 messages/s per phone
Message = tuple[str, Any]  # (SSE event name, JSON data)

router = APIRouter()


class Coalescer:
    """Frames (per camera) and step events at most every ``interval_s``, the newest winning; any other
    message goes at once, after the coalesced ones still waiting (so the order is kept)."""

    def __init__(self, interval_s: float = SSE_MIN_INTERVAL_S):
        self.interval_s = interval_s
        self.pending: dict[str, Message] = {}  # coalesced messages waiting for their slot
        self.last_sent: dict[str, float] = {}

    @staticmethod
    def key(kind: str, data: Any) -> str | None:
        if kind == "frame":
            return f"frame:{data.get('camera')}"
        if kind == "event" and data.get("type") == "step":
            return "step"
        return None

    def due(self, now: float) -> list[Message]:
        """The waiting messages whose slot has come."""
        out = []
        for key in [k for k in self.pending if now - self.last_sent.get(k, 0.0) >= self.interval_s]:
            self.last_sent[key] = now
            out.append(self.pending.pop(key))
        return out

    def offer(self, kind: str, data: Any, now: float) -> list[Message]:
        """A new message: what to send now (it may wait for its slot instead, replacing an older one)."""
        key = self.key(kind, data)
        if key is None:
            out = list(self.pending.values())
            for k in self.pending:
                self.last_sent[k] = now
            self.pending.clear()
            return [*out, (kind, data)]
        if now - self.last_sent.get(key, 0.0) >= self.interval_s:
            self.last_sent[key] = now
            return [(kind, data)]
        self.pending[key] = (kind, data)
        return []

    def next_slot(self) -> float | None:
        """When the earliest waiting message may go (monotonic time), or None."""
        return min((self.last_sent.get(k, 0.0) + self.interval_s for k in self.pending), default=None)


def message(kind: str, data: Any) -> ServerSentEvent:
    return ServerSentEvent(event=kind, raw_data=json.dumps(data, default=str, separators=(",", ":")))


@router.get(
    "/api/events",
    tags=["status"],
    dependencies=auth,
    response_class=EventSourceResponse,
    summary="Server-Sent Events: status (every status period), event (run events), frame (metadata)",
)
async def events(web: Web) -> AsyncIterator[ServerSentEvent]:
    agent, hub = web.agent, web.hub
    queue = hub.messages.subscribe()
    period = agent.config.publish.status_period_s
    coalescer = Coalescer()
    try:
        yield ServerSentEvent(retry=2000)
        # off the event loop: a real device's health() may talk to it over serial
        yield message("status", await asyncio.to_thread(agent.status))
        next_status = time.monotonic() + period
        while not hub.closed:
            for msg in coalescer.due(time.monotonic()):
                yield message(*msg)
            now = time.monotonic()
            wake = min(next_status, now + 0.5, coalescer.next_slot() or now + 0.5)
            try:
                kind, data = await asyncio.wait_for(queue.get(), timeout=max(0.0, wake - now))
            except TimeoutError:
                kind = data = None
            if kind is not None:
                for msg in coalescer.offer(kind, data, time.monotonic()):
                    yield message(*msg)
                if kind == "event" and data.get("type") == "state":
                    next_status = 0.0  # a state change: send the new status right away
            if time.monotonic() >= next_status:
                yield message("status", await asyncio.to_thread(agent.status))
                next_status = time.monotonic() + period
    finally:
        hub.messages.unsubscribe(queue)
