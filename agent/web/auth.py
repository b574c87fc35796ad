"""Per-rig pairing secret, request authentication and rate limiting for the phone page.

The secret is generated on the first start (when its file is absent), stored with mode 0600 and shown
once on the console as a pairing link and a QR code. The link carries the token in the URL fragment
(``/pair#token=...``) so it never appears in server logs or Referer headers; the pairing page posts it
once and gets an HttpOnly, SameSite=Strict cookie, which the page's own requests (fetch, EventSource,
the MJPEG ``<img>``) then carry. Scripts may send ``Authorization: Bearer <token>`` instead.
"""

from __future__ import annotations

import hmac
import secrets
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import structlog

from agent.errors import StorageError
from agent.fsutil import atomic_write

log = structlog.get_logger("phenorig.web")

COOKIE = "phenorig_token"
TOKEN_BYTES = 24  # 192 bits, 32 URL-safe characters


def token_path(config: Any) -> Path:
    """``web.token_file`` if set, else ``<spool_dir>/<rig>.web-token`` beside the rig's spool."""
    if config.web.token_file is not None:
        return Path(config.web.token_file).expanduser()
    return Path(config.storage.spool_dir).expanduser() / f"{config.rig.id}.web-token"


def load_or_create_token(path: Path) -> tuple[str, bool]:
    """Return (token, created). A new token is written atomically, readable by the owner only."""
    try:
        token = path.read_text(encoding="utf-8").strip()
        if len(token) >= 16:
            return token, False
        log.warning("pairing token file too short, generating a new one", path=str(path))
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise StorageError(f"cannot read the pairing token {path}: {exc.strerror}") from exc
    token = secrets.token_urlsafe(TOKEN_BYTES)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, token + "\n", mode=0o600)
    except OSError as exc:
        raise StorageError(f"cannot write the pairing token {path}: {exc.strerror}") from exc
    return token, True


def token_matches(token: str, given: str | None) -> bool:
    return given is not None and hmac.compare_digest(token.encode(), given.encode())


def reachable_host(bind_host: str) -> str:
    """The address a phone should use: the bind address, or this board's LAN address for 0.0.0.0."""
    if bind_host not in ("0.0.0.0", "::", ""):
        return bind_host
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing interface
            return s.getsockname()[0]
    except OSError:
        return socket.gethostname()


def print_pairing(url: str, out: TextIO | None = None) -> None:
    """Print the pairing link and its QR code (for the phone's camera) on the console."""
    import segno

    out = out or sys.stderr
    out.write(f"\nPhenoRig phone page: open this pairing link (shown once; keep it secret):\n  {url}\n\n")
    try:
        segno.make(url, error="m").terminal(out=out, compact=True)
    except Exception as exc:  # a console that cannot show the block characters still has the link
        out.write(f"(QR code not shown: {exc})\n")
    out.write("\n")
    out.flush()


class RateLimiter:
    """A token bucket: ``per_minute`` requests a minute on average, bursts up to ``burst``."""

    def __init__(self, per_minute: int, burst: int | None = None):
        self.rate = per_minute / 60.0
        self.capacity = float(burst if burst is not None else max(1, min(per_minute, 10)))
        self.tokens = self.capacity
        self.stamp = time.monotonic()
        self._lock = threading.Lock()

    def take(self) -> float:
        """0.0 if allowed (a token is used), else the seconds to wait before the next one."""
        with self._lock:
            now = time.monotonic()
            self.tokens = min(self.capacity, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return 0.0
            return (1.0 - self.tokens) / self.rate
