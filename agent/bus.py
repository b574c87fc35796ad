"""The Zenoh bus: one session per process, the PhenoRig key space, and small helpers around it.

Key space (prefix default ``phenorig``; see docs/protocol.md for payloads):

    <prefix>/<rig>/alive                      liveliness token of the agent
    <prefix>/<rig>/status                     JSON status, every status period
    <prefix>/<rig>/events                     JSON run lifecycle events
    <prefix>/<rig>/frames/<camera>/<stream>   lossless frames, JSON metadata as attachment
    <prefix>/<rig>/preview/<camera>           JPEG previews (may be dropped)
    <prefix>/<rig>/cmd/<command>              queryables for commands (JSON in, JSON out)
    <prefix>/<rig>/ack                        host -> agent: JSON list of stored frame ids
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog
import zenoh

from agent.errors import BusError, PhenoRigError
from agent.validation import loads_limited, quote

log = structlog.get_logger("phenorig.bus")

_LOG_INIT = threading.Lock()
_LOG_DONE = False


@dataclass(frozen=True)
class Keys:
    prefix: str
    rig: str

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.rig}"

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    @property
    def ack(self) -> str:
        return f"{self.base}/ack"

    def frames(self, camera: str = "*", stream: str = "*") -> str:
        return f"{self.base}/frames/{camera}/{stream}"

    def preview(self, camera: str = "*") -> str:
        return f"{self.base}/preview/{camera}"

    def cmd(self, name: str = "**") -> str:
        return f"{self.base}/cmd/{name}"


def zenoh_config(
    mode: str = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    multicast_scouting: bool = False,
) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if not shm_usable():
        # Zenoh's shared-memory transport needs a writable /dev/shm (a container or chroot may lack it,
        # and then the session fails to open); frames go over TCP/loopback just as well without it.
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def shm_usable(path: str = "/dev/shm") -> bool:
    return os.path.isdir(path) and os.access(path, os.W_OK | os.X_OK)


def open_session(section: Any) -> zenoh.Session:
    """Open one Zenoh session from a ``ZenohSection`` (or anything with the same fields)."""
    global _LOG_DONE
    with _LOG_INIT:
        if not _LOG_DONE:
            zenoh.init_log_from_env_or("error")
            _LOG_DONE = True
    try:
        return zenoh.open(
            zenoh_config(section.mode, section.listen, section.connect, section.multicast_scouting)
        )
    except Exception as exc:  # zenoh raises ZError for bad endpoints, ports in use ...
        raise BusError(
            f"cannot open the Zenoh session ({section.mode}, listen={section.listen}, "
            f"connect={section.connect}): {exc}"
        ) from exc


def recv_timeout(handler: Any, timeout: float) -> Any | None:
    """Receive from a zenoh channel handler with a deadline (the handlers have no timed recv)."""
    end = time.monotonic() + timeout
    delay = 0.0005
    while True:
        item = handler.try_recv()
        if item is not None:
            return item
        if time.monotonic() >= end:
            return None
        time.sleep(delay)
        delay = min(delay * 2, 0.005)


def _json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), default=str).encode()


def serve_commands(
    session: zenoh.Session, keys: Keys, handler: Callable[[str, dict[str, Any]], Any]
) -> zenoh.Queryable:
    """Declare ``<rig>/cmd/**``: the command name is the key's tail, the JSON payload its arguments.

    Replies ``{"ok": true, "result": ...}`` or an error reply ``{"ok": false, "error": type, "message":
    ...}``. Bad input never changes anything: the handler validates before acting.
    """
    base = keys.cmd("")

    def on_query(query: zenoh.Query) -> None:
        name = str(query.key_expr)[len(base) :]
        try:
            try:  # size and nesting checked before parsing; the same category as HTTP's 422
                args = loads_limited(query.payload.to_bytes() or b"{}") if query.payload is not None else {}
            except ValueError as exc:
                bad = {"ok": False, "error": "ArgumentError", "message": f"{name}: {exc}"}
                query.reply_err(_json_bytes(bad), encoding=zenoh.Encoding.APPLICATION_JSON)
                return
            try:
                result = handler(name, args)
                query.reply(
                    query.key_expr,
                    _json_bytes({"ok": True, "result": result}),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                )
            except PhenoRigError as exc:
                query.reply_err(
                    _json_bytes({"ok": False, "error": type(exc).__name__, "message": str(exc)}),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                )
            except Exception as exc:  # a bug must still answer the caller, and be logged
                log.exception("command failed", command=name)
                query.reply_err(
                    _json_bytes({"ok": False, "error": "InternalError", "message": quote(str(exc), 300)}),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                )
        finally:
            query.drop()  # the reply is final only once the query is dropped

    return session.declare_queryable(keys.cmd("**"), on_query)


def call(
    session: zenoh.Session, keys: Keys, command: str, args: dict[str, Any] | None = None, timeout: float = 5.0
) -> Any:
    """Send a command to an agent and return its result; raises the agent's error as ``BusError``."""
    replies = session.get(keys.cmd(command), payload=_json_bytes(args or {}), timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())["result"]
        body = reply.err.payload.to_bytes()
        try:
            err = json.loads(body)
            raise BusError(f"{command}: {err.get('error')}: {err.get('message')}")
        except ValueError:
            raise BusError(f"{command}: {body.decode(errors='replace')}") from None
    raise BusError(f"{command}: no agent answered on {keys.cmd(command)} within {timeout} s")
