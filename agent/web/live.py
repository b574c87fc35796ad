"""Live data for the phone page: previews, last-frame metadata, thumbnails and pushed messages.

Everything here is fed from what the agent already publishes on its Zenoh session (JPEG previews, the
frame metadata attachments, run events), so the web page adds no work to the capture path: a run's
previews are the rate-limited, drop-under-congestion ones the publisher makes anyway. Only when the
rig is idle and someone watches a camera does the hub grab preview frames itself, at a low rate, and
it stops grabbing the moment a run starts.

Producers run on Zenoh and engine threads; consumers are asyncio streams on the server's loop, so
messages cross over with ``call_soon_threadsafe`` into bounded queues that drop the oldest item: a
slow phone gets fewer updates, never a backlog, and never slows a producer.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import structlog

from agent import codec
from agent.drivers.base import Role, Trigger, role_of
from agent.errors import PhenoRigError

log = structlog.get_logger("phenorig.web")

# Frame metadata the page shows; the rest (ground truth, intrinsics, camera pose) stays off the phone.
FRAME_KEYS = (
    "frame_id",
    "run_id",
    "plan",
    "step",
    "steps",
    "camera",
    "stream",
    "sequence",
    "trigger_id",
    "capture_ns",
    "publish_ns",
    "exposure_us",
    "gain",
    "white_balance_k",
    "settings",
    "pose",
    "width",
    "height",
)
IDLE_PREVIEW_MAX_FPS = 5.0
IDLE_GRAB_TIMEOUT_S = 2.0  # a run starting meanwhile waits at most this for a driver's grab lock
THUMBNAILS = 16  # kept; the page shows the newest 8 (a little slack for pages loading them)


class Broadcast:
    """Fan-out from any thread to asyncio queues on one loop."""

    def __init__(self, maxsize: int = 64):
        self.maxsize = maxsize
        self.loop: asyncio.AbstractEventLoop | None = None
        self._queues: set[asyncio.Queue] = set()

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(self.maxsize)
        self._queues.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._queues.discard(q)

    def publish(self, item: Any) -> None:
        loop = self.loop
        if loop is None or not self._queues:
            return
        try:
            loop.call_soon_threadsafe(self._deliver, item)
        except RuntimeError:  # the loop has closed: the server is stopping
            pass

    def _deliver(self, item: Any) -> None:
        for q in list(self._queues):
            if q.full():
                q.get_nowait()  # drop the oldest: the newest state matters most
            q.put_nowait(item)


@dataclass
class Picture:
    """One preview JPEG with what is known about the frame it came from."""

    id: int
    camera: str
    jpeg: bytes
    received_ns: int
    meta: dict[str, Any] = field(default_factory=dict)


class LiveHub:
    def __init__(self, agent: Any):
        self.agent = agent
        self.messages = Broadcast(maxsize=128)  # SSE: ("event"|"frame"|..., payload)
        self.pictures = Broadcast(maxsize=4)  # MJPEG: Picture
        self.latest: dict[str, Picture] = {}
        self.last_meta: dict[str, dict[str, Any]] = {}
        self.thumbnails: deque[Picture] = deque(maxlen=THUMBNAILS)
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._watchers: dict[str, int] = {}
        self._closed = threading.Event()
        self._wake = threading.Event()
        self._declared: list[Any] = []
        self._idle_thread: threading.Thread | None = None
        self._idle_errors: dict[str, str] = {}
        self.idle_grabs = 0

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        session = self.agent.session
        if session is not None:
            keys = self.agent.keys
            self._declared.append(session.declare_subscriber(keys.preview("*"), self._on_preview))
            self._declared.append(session.declare_subscriber(keys.frames("*", "*"), self._on_frame))
        self.agent.add_event_listener(self._on_event)
        self._idle_thread = threading.Thread(target=self._idle_loop, name="web-preview", daemon=True)
        self._idle_thread.start()

    def stop(self) -> None:
        self._closed.set()
        self._wake.set()
        for d in self._declared:
            try:
                d.undeclare()
            except Exception:
                pass
        self._declared.clear()
        if self._idle_thread is not None:
            self._idle_thread.join(5.0)

    # -- inputs (Zenoh and engine threads) ----------------------------------------------------
    def _on_event(self, event: dict[str, Any]) -> None:
        if not self.closed:
            self.messages.publish(("event", event))
            self._wake.set()  # a run ended: idle previews may resume

    def _on_frame(self, sample: Any) -> None:
        attachment = sample.attachment
        if attachment is None:
            return
        try:
            meta = json.loads(attachment.to_bytes())
        except ValueError:
            return
        slim = {k: meta.get(k) for k in FRAME_KEYS}
        slim["source"] = "run"
        camera = str(meta.get("camera"))
        self.last_meta[camera] = slim
        self.messages.publish(("frame", slim))

    def _on_preview(self, sample: Any) -> None:
        camera = str(sample.key_expr).rsplit("/", 1)[-1]
        # a run's preview follows its frame's metadata on the bus; anything else (a test capture) has none
        meta = self.last_meta.get(camera) or {}
        recent = meta.get("source") == "run" and time.time_ns() - (meta.get("capture_ns") or 0) < 2e9
        self.add_picture(camera, sample.payload.to_bytes(), dict(meta) if recent else {"camera": camera})

    def snapshot(self) -> dict[str, Any]:
        """Last frame metadata per camera and the newest thumbnails (for ``/api/frames``)."""
        with self._lock:
            thumbs = [
                {
                    "id": p.id,
                    "camera": p.camera,
                    "received_ns": p.received_ns,
                    "url": f"/api/thumbnails/{p.id}.jpg",
                    "meta": p.meta,
                }
                for p in reversed(self.thumbnails)
            ]
        return {"last": dict(self.last_meta), "thumbnails": thumbs[:8]}

    def thumbnail(self, picture_id: int) -> Picture | None:
        with self._lock:
            return next((p for p in self.thumbnails if p.id == picture_id), None)

    def add_picture(self, camera: str, jpeg: bytes, meta: dict[str, Any], thumbnail: bool = True) -> Picture:
        """A new preview picture; ``thumbnail``: keep it among the last frames (captures, not idle previews)."""
        pic = Picture(id=next(self._ids), camera=camera, jpeg=jpeg, received_ns=time.time_ns(), meta=meta)
        with self._lock:
            self.latest[camera] = pic
            if thumbnail:
                self.thumbnails.append(pic)
        self.pictures.publish(pic)
        return pic

    # -- watchers and idle previews ------------------------------------------------------------
    def watch(self, camera: str) -> None:
        with self._lock:
            self._watchers[camera] = self._watchers.get(camera, 0) + 1
        self._wake.set()

    def unwatch(self, camera: str) -> None:
        with self._lock:
            n = self._watchers.get(camera, 0) - 1
            if n > 0:
                self._watchers[camera] = n
            else:
                self._watchers.pop(camera, None)

    def watched(self) -> list[str]:
        with self._lock:
            return list(self._watchers)

    def _idle_loop(self) -> None:
        fps = min(self.agent.config.publish.preview_max_fps, IDLE_PREVIEW_MAX_FPS)
        period = 1.0 / fps
        while not self._closed.is_set():
            cameras = self.watched()
            engine = self.agent.engine
            if not cameras or engine is None or engine.busy():
                self._wake.wait(period)  # woken by a new watcher or a run event
                self._wake.clear()
                continue
            t0 = time.monotonic()
            for name in cameras:
                if engine.busy() or self._closed.is_set():
                    break  # a run started: its own frames feed the preview now
                self._grab_preview(name)
            self._closed.wait(max(0.0, period - (time.monotonic() - t0)))

    def _grab_preview(self, name: str) -> None:
        cam = self.agent.devices.get(name)
        if cam is None or role_of(cam) != Role.CAMERA:
            return
        try:
            if cam.settings().trigger_mode == "external":
                return  # it would only wait for a trigger line nobody pulls while idle
        except PhenoRigError:
            pass
        now = time.time_ns()
        try:
            fs = cam.grab(Trigger(trigger_id=f"preview:{now}", requested_ns=now), timeout=IDLE_GRAB_TIMEOUT_S)
            stream = next(iter(fs.frames))
            frame = fs.frames[stream]
            cfg = self.agent.config.publish
            jpeg = codec.preview_jpeg(frame.image, cfg.preview_width, cfg.preview_quality)
        except PhenoRigError as exc:
            if self._idle_errors.get(name) != str(exc):  # say it once, not at 5 Hz
                log.warning("idle preview grab failed", device=name, error=str(exc))
                self._idle_errors[name] = str(exc)
            return
        self._idle_errors.pop(name, None)
        self.idle_grabs += 1
        s = fs.settings
        meta = {
            "camera": name,
            "stream": stream,
            "trigger_id": fs.trigger_id,
            "capture_ns": frame.capture_ns,
            "sequence": frame.sequence,
            "exposure_us": s.get("exposure_us"),
            "gain": s.get("gain"),
            "white_balance_k": s.get("white_balance_k"),
            "settings": s,
            "width": int(frame.image.shape[1]),
            "height": int(frame.image.shape[0]),
            "source": "preview",
        }
        self.last_meta[name] = meta
        self.add_picture(name, jpeg, meta, thumbnail=False)
        self.messages.publish(("frame", meta))
