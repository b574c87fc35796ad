"""The host's receive path for frames: metadata, the payload out of Zenoh, its checksum on a worker
while the next frame is taken.

``receive_lane`` is the loop every frame consumer of the host runs (the recorder's lanes, and
bench/throughput.py, which measures this very loop). It looks one frame ahead: frame *i* is taken
(metadata parsed, payload copied out); when frame *i+1* is already waiting, frame *i*'s checksum is
started on a worker and runs while frame *i+1* is taken, and frame *i* is handed on after that;
when nothing is waiting, frame *i* is checked on the loop itself and handed on at once (there is
nothing to overlap then, and a hand-over to a worker would only add its own cost: ~0.2 ms of CPU a
frame on a loaded machine, bench/throughput.py). Frames are handed on one at a time, in the order
they came, each only once its own check has finished, and a frame is acknowledged only after it is
stored, so a frame whose check has not finished is never acknowledged. The look-ahead is one frame:
the bound that keeps the FIFO's back-pressure on the agent intact.

The payload: zenoh-python 1.10's wheels are built for the stable ABI of Python 3.9 (``cp39-abi3``),
where ``ZBytes`` can export no buffer (its ``__getbuffer__`` exists only in builds for Python 3.11+),
and a shared-memory ``ZShm`` exports none either. So ``to_bytes()`` copies the payload once, the one
copy a host cannot avoid today; where a ``ZBytes`` does export its buffer, ``memoryview`` is used
and that copy goes too (``ZBYTES_EXPORTS_BUFFER``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any

import zenoh

from agent import codec, meta_json
from agent.bus import recv_timeout
from agent.errors import StorageError

CHECK_TIMEOUT_S = 10.0  # a checksum of the largest frame takes milliseconds; more is a hung worker


def _exports_buffer() -> bool:
    try:
        memoryview(zenoh.ZBytes(b"probe"))
    except TypeError:
        return False
    return True


ZBYTES_EXPORTS_BUFFER = _exports_buffer()


def payload_of(sample: zenoh.Sample) -> bytes | memoryview:
    """The sample's payload without a copy where this zenoh-python allows it, else its one copy."""
    if ZBYTES_EXPORTS_BUFFER:
        return memoryview(sample.payload)
    return sample.payload.to_bytes()


@dataclass
class IncomingFrame:
    """A frame taken off the bus; its checksum may be running on the worker (``check_aside``)."""

    key: str
    meta: dict[str, Any]
    payload: bytes | memoryview
    _check: Future | None = None

    def matches(self, timeout_s: float = CHECK_TIMEOUT_S) -> bool:
        """Whether the payload matches the checksum its metadata names (waits for the worker, or
        checks here if it was never handed to one). Raises ``StorageError`` for an algorithm this
        host does not know (as ``codec.verify``), or a check that did not finish in time."""
        if self._check is None:
            return codec.verify(self.payload, self.meta)
        try:
            return self._check.result(timeout_s)
        except FutureTimeout as exc:
            raise StorageError(f"checksum not finished within {timeout_s:.0f} s") from exc


class FrameIntake:
    """Takes frames off Zenoh samples; their checksums run on ``workers`` threads (crc32c and xxhash
    release the GIL, so a check runs beside the receive loop, not after it); with 0 workers every
    check runs in place (the serial path the bench measures beside this one)."""

    def __init__(self, workers: int = 1, name: str = "frame-check"):
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name) if workers else None

    def take(self, sample: zenoh.Sample) -> IncomingFrame:
        """Parse the metadata and take the payload. A sample without metadata, or metadata that is
        not a JSON object, raises ``StorageError`` (``ValueError`` for bad JSON)."""
        key = str(sample.key_expr)
        if sample.attachment is None:
            raise StorageError(f"frame on {key} has no metadata attachment")
        meta = meta_json.loads(sample.attachment.to_bytes())
        if not isinstance(meta, dict):
            raise StorageError(f"frame on {key}: its metadata is not a JSON object")
        return IncomingFrame(key, meta, payload_of(sample))

    def check_aside(self, frame: IncomingFrame) -> None:
        """Start the frame's checksum on a worker (its ``matches`` then waits for it)."""
        if frame._check is None and self._pool is not None:
            try:
                frame._check = self._pool.submit(codec.verify, frame.payload, frame.meta)
            except RuntimeError:  # shut down (the consumer is closing): ``matches`` checks in place
                pass

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=False)


def receive_lane(
    handler: Any,
    intake: FrameIntake,
    handle: Callable[[IncomingFrame], None],
    refuse: Callable[[Any, Exception], None],
    stop: threading.Event,
    poll_s: float = 0.05,
    until: Callable[[], bool] | None = None,
) -> None:
    """Receive from ``handler`` (a FIFO channel) until ``stop`` is set (or ``until()`` is true after
    a frame), one frame ahead: see the module doc. ``handle`` gets each frame in order; ``refuse``
    gets a sample that is not a frame and why (it is not handed on, so never acknowledged). A frame
    taken before the stop is still handed on: nothing taken is dropped."""
    ahead: IncomingFrame | None = None
    while not stop.is_set():
        sample = handler.try_recv() if ahead is not None else recv_timeout(handler, poll_s)
        taken = None
        if sample is not None:
            if ahead is not None:  # a frame waits behind it: check it on the worker meanwhile
                intake.check_aside(ahead)
            try:
                taken = intake.take(sample)
            except (StorageError, ValueError) as exc:
                refuse(sample, exc)
                continue
        elif ahead is None:
            continue
        if ahead is not None:  # the next frame is taken (or nothing else is waiting)
            handle(ahead)
        ahead = taken
        if until is not None and until():
            break
    if ahead is not None:
        handle(ahead)
