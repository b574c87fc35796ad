"""Frames onto the bus from one thread, in order, while the caller gets the next frame ready.

A frame's way out is: its checksum and metadata, the spool (fsynced), then Zenoh's ``put`` (which
copies the payload into Zenoh and then waits, with ``CongestionControl.BLOCK``, until the transport
has taken it). Done one after the other on one thread, the next frame's checksum waits for the
previous frame's put. ``FrameSender`` takes the put off the caller: frame *i*'s checksum and spool
write run on the caller while frame *i-1* is put here. The checksums (crc32c, xxhash) and the put
release the GIL, so both run at once (bench/throughput.py measures it).

Nothing is dropped. The queue is bounded (``depth`` frames): a caller faster than the bus waits
for room, for at most ``timeout_s``; a frame that finds no room in that time, or whose put fails,
is reported to ``on_unsent`` with the reason. Frames from a spool stay there until the host
acknowledges them, so the publisher's re-send path publishes them again.

A payload handed over belongs to the sender until its put has returned: drivers grab each frame
into a new grab buffer (``codec.grab_buffer``), never into one that is still queued.

``depth=0`` puts each frame on the caller instead, with no thread (the serial path, which
bench/throughput.py measures beside the threaded one: on a machine whose cores are busy, hand-overs
between threads cost more than the overlap gains).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import structlog

log = structlog.get_logger("phenorig.publisher")

Payload = bytes | bytearray | memoryview
_STOP = object()


class FrameSender:
    def __init__(
        self,
        put: Callable[[dict[str, Any], Payload], None],
        on_unsent: Callable[[dict[str, Any], str], None],
        depth: int = 4,
        name: str = "frame-send",
    ):
        self._put = put
        self._on_unsent = on_unsent
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._busy = 0  # frames queued or being put
        self._idle = threading.Condition()
        self.sent = 0
        self.unsent = 0
        self._closed = False
        self._thread = None
        if depth > 0:
            self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
            self._thread.start()

    def submit(self, meta: dict[str, Any], payload: Payload, timeout_s: float) -> bool:
        """Queue one frame; False (and ``on_unsent``) when the queue had no room within ``timeout_s``
        or the sender is closed."""
        if self._closed:
            self._unsent(meta, "the publisher is closed")
            return False
        if self._thread is None:  # serial: put here, now
            return self._put_one(meta, payload)
        with self._idle:
            self._busy += 1
        try:
            self._queue.put((meta, payload), timeout=timeout_s)
        except queue.Full:
            self._finished()
            self._unsent(meta, f"the bus took no frame for {timeout_s:.0f} s")
            return False
        return True

    def flush(self, timeout_s: float) -> bool:
        """Wait until every queued frame has been put (or reported unsent); False on timeout."""
        end = time.monotonic() + timeout_s
        with self._idle:
            while self._busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(left)
        return True

    def close(self, timeout_s: float) -> None:
        """Put what is queued (for at most ``timeout_s``), then stop the thread."""
        if self._closed:
            return
        self.flush(timeout_s)
        self._closed = True
        if self._thread is None:
            return
        try:
            self._queue.put(_STOP, timeout=1.0)
        except queue.Full:  # the put is stuck in Zenoh: the daemon thread ends with the process
            log.warning("frame sender still busy at close: frames left to the spool", frames=self.pending)
            return
        self._thread.join(timeout_s)

    @property
    def pending(self) -> int:
        with self._idle:
            return self._busy

    # -- the sending thread -----------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=1.0)
            except queue.Empty:
                continue  # idle: the stop comes through the queue, after what was queued before it
            if item is _STOP:
                return
            try:
                self._put_one(*item)
            finally:
                self._finished()

    def _put_one(self, meta: dict[str, Any], payload: Payload) -> bool:
        try:
            self._put(meta, payload)
        except Exception as exc:  # Zenoh refused it (session closed, link down): re-sent later
            self._unsent(meta, f"{type(exc).__name__}: {exc}")
            return False
        self.sent += 1
        return True

    def _finished(self) -> None:
        with self._idle:
            self._busy -= 1
            if not self._busy:
                self._idle.notify_all()

    def _unsent(self, meta: dict[str, Any], reason: str) -> None:
        with self._idle:  # the caller (no room) and the sending thread (a failed put) both count
            self.unsent += 1
        try:
            self._on_unsent(meta, reason)
        except Exception:
            log.exception("unsent-frame listener failed", frame_id=meta.get("frame_id"))
