"""Frame publication: metadata, encoding, spool first, then the bus; previews; acknowledgements.

A frame's identity is ``<run_id>:<step>:<camera>:<stream>``: the host de-duplicates by it and
acknowledges it, and only then is it deleted from the spool. Unacknowledged frames are re-sent.

The frame path has no copy of its own: a frame grabbed into a grab buffer is its own payload (the
only copy on the way to the wire is Zenoh's, into its ``ZBytes``). By default its checksum and its put
both run on the caller (``SEND_QUEUE_FRAMES``; a sender thread is an option, agent/frame_sender.py).
What a frame costs beyond raw Zenoh's ``tobytes`` + ``put`` is, line by line, in bench/frame_profile.py:
the CRC-32C (the fastest package installed, agent/codec.py) and ~10 µs of Python (the metadata dict,
its JSON by orjson, agent/meta_json.py).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import structlog
import zenoh

from agent import codec, meta_json
from agent.bus import Keys
from agent.capture.spool import Spool
from agent.drivers.base import FrameSet
from agent.frame_sender import FrameSender
from agent.validation import loads_limited

log = structlog.get_logger("phenorig.publisher")

METADATA_VERSION = 1
CHECKSUM_TIMEOUT_S = 10.0  # a CRC-32C of the largest frame takes milliseconds; more means a hung worker
# frames the sender thread may hold between the spool and the bus; 0: each put on the caller. At idle on
# 2 cores (bench/throughput.py, 24 rounds) the put on the caller kept 0.96 of raw Zenoh's frames/s and
# a 4-frame sender thread 0.85: the hand-overs between threads cost more than the overlap gained
SEND_QUEUE_FRAMES = 0
# longer than Zenoh's own BLOCK limit (congestion wait_before_close, 5 s by default) on every queued put
SEND_TIMEOUT_S = 30.0
CLOSE_TIMEOUT_S = 5.0  # at shutdown: what is not on the bus by then stays in the spool for the re-send


def frame_id(run_id: str, step: int, camera: str, stream: str) -> str:
    return f"{run_id}:{step}:{camera}:{stream}"


class FramePublisher:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        spool: Spool,
        publish: Any,
        send_queue: int = SEND_QUEUE_FRAMES,
    ):
        """``send_queue``: frames the sender thread may hold; 0 puts each frame on the caller."""
        self.session = session
        self.keys = keys
        self.spool = spool
        self.publish_cfg = publish
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._last_preview: dict[str, float] = {}
        self._lock = threading.Lock()
        self._pub_lock = threading.Lock()
        self.sequence = 0
        self.acked = 0
        self.resent = 0
        self._sent_at: dict[str, float] = {}  # frame_id -> monotonic time of the last publication
        self.on_ack: list[Any] = []  # callables(count) run after acknowledgements freed spool room
        # CRC-32C of a frame set's payloads on a worker (crc32c releases the GIL): the checksum of one
        # stream runs while the next one is encoded
        self._checksums = ThreadPoolExecutor(max_workers=1, thread_name_prefix="frame-crc")
        self._sender = FrameSender(self._put, self._unsent, depth=send_queue)
        self._ack_sub = session.declare_subscriber(keys.ack, self._on_ack)

    def close(self) -> None:
        self._sender.close(CLOSE_TIMEOUT_S)
        self._checksums.shutdown(wait=False, cancel_futures=True)
        try:
            self._ack_sub.undeclare()
        except Exception:
            pass
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass

    # -- acknowledgements ---------------------------------------------------------------------
    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ids = loads_limited(sample.payload.to_bytes(), max_bytes=4 * 1024 * 1024)["frame_ids"]
            if not isinstance(ids, list):
                raise ValueError("frame_ids is not a list")
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("bad acknowledgement ignored", error=str(exc))
            return
        ids = [str(i) for i in ids]
        removed = self.spool.ack(ids)
        self.acked += removed
        with self._lock:
            for fid in ids:
                self._sent_at.pop(fid, None)
        for fn in list(self.on_ack):
            try:
                fn(removed)
            except Exception:
                log.exception("acknowledgement listener failed")

    # -- publishing ---------------------------------------------------------------------------
    def _publisher(self, key: str, express: bool = False) -> zenoh.Publisher:
        with self._pub_lock:  # the engine and the re-send thread both publish
            pub = self._publishers.get(key)
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.DATA,
                    express=express,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                self._publishers[key] = pub
            return pub

    def build_meta(
        self,
        run: Any,
        step: Any,
        frameset: FrameSet,
        stream: str,
        image: np.ndarray,
        encoding: str,
        pose: dict[str, Any],
    ) -> dict[str, Any]:
        frame = frameset.frames[stream]
        s = frameset.settings
        with self._lock:
            self.sequence += 1
            seq = self.sequence
        meta = {
            "version": METADATA_VERSION,
            "frame_id": frame_id(run.run_id, step.index, frameset.camera, stream),
            "rig": self.keys.rig,
            "run_id": run.run_id,
            "plan": run.plan_name,
            "step": step.index,
            "steps": len(run.steps),
            "expected_frames": run.expected_frames,
            "camera": frameset.camera,
            "stream": stream,
            "sequence": seq,
            "device_sequence": frame.sequence,
            "trigger_id": frameset.trigger_id,
            "capture_ns": frame.capture_ns,
            "device_ts_ns": frame.device_ts_ns,
            "publish_ns": None,
            "exposure_us": s.get("exposure_us"),
            "gain": s.get("gain"),
            "white_balance_k": s.get("white_balance_k"),
            "settings": s,
            "pose": pose,
            "width": int(image.shape[1]),
            "height": int(image.shape[0]),
            "channels": int(image.shape[2]) if image.ndim == 3 else 1,
            "dtype": str(image.dtype),
            "shape": list(image.shape),
            "encoding": encoding,
            "channel_order": "rgb" if image.ndim == 3 else None,
            "units": {"depth": "mm", "thermal": "degC"}.get(stream),
            "intrinsics": frameset.intrinsics,
            **frameset.extra,
            **frame.extra,
        }
        if frameset.ground_truth is not None:
            meta["ground_truth"] = frameset.ground_truth
        return meta

    def prepare(
        self, run: Any, step: Any, frameset: FrameSet, pose: dict[str, Any]
    ) -> list[tuple[dict[str, Any], bytes | bytearray]]:
        """(metadata with checksum, payload) of every stream of a frame set. A raw frame grabbed into a
        grab buffer (``codec.grab_buffer``) is its own payload: no copy. With several streams the
        checksums run on the worker while the next stream is encoded; the last one (or a lone one) is
        computed here, where handing it over would cost more than the checksum itself (~0.1 ms a
        frame), while the sender thread puts the previous frame on the bus."""
        streams = list(frameset.frames.items())
        algorithm = getattr(self.publish_cfg, "checksum", codec.CRC32C)
        pending = []
        for i, (stream, frame) in enumerate(streams):
            encoding = codec.choose_encoding(frame.image, self.publish_cfg.frame_encoding)
            payload = codec.encode(frame.image, encoding, self.publish_cfg.png_compression)
            last = i == len(streams) - 1
            crc = None if last else self._checksums.submit(codec.checksum, payload, algorithm)
            meta = self.build_meta(run, step, frameset, stream, frame.image, encoding, pose)
            meta["checksum_algorithm"] = algorithm
            pending.append((meta, payload, crc))
        prepared = []
        for meta, payload, crc in pending:
            meta["checksum"] = (
                codec.checksum(payload, algorithm) if crc is None else crc.result(CHECKSUM_TIMEOUT_S)
            )
            prepared.append((meta, payload))
        return prepared

    def publish_frameset(self, run: Any, step: Any, frameset: FrameSet, pose: dict[str, Any]) -> int:
        """Spool then publish every stream of a frame set; returns the number of frames."""
        prepared = self.prepare(run, step, frameset, pose)
        # spool first (fsynced, the whole set together), then the bus; SpoolFull propagates: the engine
        # suspends, nothing is dropped. An identity already spooled (a step re-done after a restart, or
        # a retry after SpoolFull) keeps its first copy, which the re-send path publishes.
        written = self.spool.put_set(prepared)
        for (meta, payload), new in zip(prepared, written, strict=True):
            if new:
                self.send(meta, payload)
        for frame in frameset.frames.values():
            self.preview(frameset.camera, frame.image)
        return len(prepared)

    def send(self, meta: dict[str, Any], payload: bytes | bytearray) -> None:
        """Hand a prepared frame to the sender thread (in order, bounded, nothing dropped: a frame it
        cannot put is logged and, spooled, re-sent). ``flush`` waits until it is on the bus."""
        with self._lock:
            self._sent_at[meta["frame_id"]] = time.monotonic()  # queued counts as sent for re-sends
        self._sender.submit(meta, payload, SEND_TIMEOUT_S)

    def flush(self, timeout_s: float = SEND_TIMEOUT_S) -> bool:
        """Wait until every frame handed to ``send`` has been put on the bus; False on timeout."""
        return self._sender.flush(timeout_s)

    @property
    def unsent(self) -> int:
        """Frames the sender could not put (each logged; spooled ones are re-sent)."""
        return self._sender.unsent

    def _unsent(self, meta: dict[str, Any], reason: str) -> None:
        with self._lock:
            self._sent_at.pop(meta["frame_id"], None)  # due for the next periodic re-send
        log.warning(
            "frame not put on the bus: it stays in the spool and is re-sent",
            frame_id=meta["frame_id"],
            run_id=meta.get("run_id"),
            device=meta.get("camera"),
            step=meta.get("step"),
            reason=reason,
        )

    def _put(self, meta: dict[str, Any], payload: bytes | bytearray) -> None:
        """One frame onto Zenoh, now (the sender thread; re-sends on their own thread)."""
        meta = {**meta, "publish_ns": time.time_ns()}
        key = self.keys.frames(meta["camera"], meta["stream"])
        self._publisher(key).put(
            payload,
            encoding=zenoh.Encoding(meta["encoding"]),
            attachment=meta_json.dumps(meta),
        )

    def resend_pending(self, run_id: str | None = None, older_than_s: float | None = None) -> int:
        """Publish unacknowledged frames again (after a reconnect or restart). With ``older_than_s``,
        only those last sent longer ago than that (an acknowledgement was probably lost)."""
        ids = None
        if older_than_s is not None:
            cutoff = time.monotonic() - older_than_s
            with self._lock:
                ids = {fid for fid in self.spool.frame_ids(run_id) if self._sent_at.get(fid, 0.0) < cutoff}
            if not ids:
                return 0
        n = 0
        for meta, payload in self.spool.pending(run_id, ids):
            with self._lock:
                self._sent_at[meta["frame_id"]] = time.monotonic()
            self._put(meta, payload)  # on the caller's (re-send) thread: new frames keep their queue
            n += 1
        self.resent += n
        if n:
            log.info("re-sent unacknowledged frames", count=n)
        return n

    def preview(self, camera: str, image: np.ndarray) -> None:
        """Lossy JPEG preview, rate-limited, dropped under congestion: it never stalls capture."""
        now = time.monotonic()
        if now - self._last_preview.get(camera, 0.0) < 1.0 / self.publish_cfg.preview_max_fps:
            return
        self._last_preview[camera] = now
        key = self.keys.preview(camera)
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_LOW,
                encoding=zenoh.Encoding.IMAGE_JPEG,
            )
            self._publishers[key] = pub
        jpeg = codec.preview_jpeg(image, self.publish_cfg.preview_width, self.publish_cfg.preview_quality)
        pub.put(jpeg)
