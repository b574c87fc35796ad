"""The host recorder: subscribes to agents' frames and events and writes recorded runs.

Lossless by construction: the frame subscriber uses a bounded FIFO channel, so a slow disk applies
back-pressure to the publisher (which blocks, its frames safe in the board's spool) instead of
dropping; every frame is verified against its checksum, de-duplicated by identity, written and fsynced
before it is acknowledged; a run is marked complete only when every expected frame is stored.
"""

from __future__ import annotations

import json
import os
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog
import zenoh

from agent import codec
from agent.bus import Keys, call, recv_timeout
from agent.errors import BusError, StorageError
from host.runs import FRAMES_INDEX, MANIFEST, write_json_atomic

log = structlog.get_logger("phenorig.recorder")

_EXT = {codec.PNG: ".png"}


def _frame_file_name(meta: dict[str, Any]) -> str:
    stem = f"{int(meta['step']):05d}_{meta['camera']}_{meta['stream']}"
    if meta["encoding"].startswith(codec.PNG):
        return stem + ".png"
    if meta["dtype"] in ("uint8", "uint16"):
        return stem + ".png"
    return stem + ".tiff"  # float32 thermal (degC) as a float TIFF


class RunWriter:
    """One recorded run on disk; survives a recorder restart (state is re-read from disk)."""

    def __init__(self, root: Path, rig: str, run_id: str):
        self.path = root / rig / run_id
        (self.path / "frames").mkdir(parents=True, exist_ok=True)
        (self.path / "products").mkdir(exist_ok=True)
        self.rig, self.run_id = rig, run_id
        self.stored: set[str] = set()
        self._save_lock = threading.Lock()  # the frame and event threads both save the manifest
        self.duplicates = 0
        self.rejected = 0
        mf = self.path / MANIFEST
        self.manifest: dict[str, Any] = (
            json.loads(mf.read_text())
            if mf.exists()
            else {
                "run_id": run_id,
                "rig": rig,
                "status": "recording",
                "expected_frames": None,
                "received_frames": 0,
                "created_ns": time.time_ns(),
            }
        )
        self._repair_index()
        self._index = open(self.path / FRAMES_INDEX, "a", encoding="utf-8")

    def _repair_index(self) -> None:
        """Re-read stored frame ids; drop a last line torn by a crash (its frame is re-sent)."""
        index = self.path / FRAMES_INDEX
        if not index.exists():
            return
        good = []
        for line in index.read_text().splitlines():
            try:
                meta = json.loads(line)
            except ValueError:
                continue
            if (self.path / meta["file"]).exists():
                good.append(line)
                self.stored.add(meta["frame_id"])
        tmp = index.with_suffix(".tmp")
        tmp.write_text("".join(g + "\n" for g in good))
        os.replace(tmp, index)

    def close(self) -> None:
        self._index.close()

    def set_plan(self, info: dict[str, Any]) -> None:
        for key in ("plan_name", "plan", "steps", "expected_frames", "config_digest", "config_source"):
            if key in info:
                self.manifest[key] = info[key]
        self.save()

    def set_agent_state(self, state: str, event: dict[str, Any]) -> None:
        self.manifest["agent_state"] = state
        if state == "running" and "started_ns" not in self.manifest:
            self.manifest["started_ns"] = event.get("time_ns")
        if state in ("completed", "aborted", "faulted"):
            self.manifest["ended_ns"] = event.get("time_ns")
            if event.get("error"):
                self.manifest["agent_error"] = event["error"]
        self._update_status()
        self.save()

    def store(self, meta: dict[str, Any], payload: bytes) -> bool:
        """Verify and write one frame. Returns False for a duplicate (already stored)."""
        fid = meta["frame_id"]
        if fid in self.stored:
            self.duplicates += 1
            return False
        identity = f"{meta['run_id']}:{meta['step']}:{meta['camera']}:{meta['stream']}"
        steps = self.manifest.get("steps")
        n_steps = len(steps) if isinstance(steps, list) else meta.get("steps")
        if fid != identity or (n_steps is not None and not 0 <= int(meta["step"]) < int(n_steps)):
            self.rejected += 1
            raise StorageError(f"frame {fid}: identity does not match its metadata or the run's steps")
        if codec.checksum(payload) != meta.get("checksum"):
            self.rejected += 1
            raise StorageError(f"frame {fid}: payload does not match its checksum")
        if self.manifest.get("expected_frames") is None and meta.get("expected_frames"):
            self.manifest["expected_frames"] = meta["expected_frames"]
            self.manifest.setdefault("plan_name", meta.get("plan"))
        name = _frame_file_name(meta)
        target = self.path / "frames" / name
        tmp = target.with_name(target.name + ".tmp")
        if meta["encoding"].startswith(codec.PNG):
            data = payload  # already PNG: store the exact bytes that were sent
        else:
            image = codec.decode(payload, meta["encoding"], meta["dtype"], meta["shape"])
            ext = target.suffix
            if ext == ".png" and image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(ext, image.astype(np.float32) if ext == ".tiff" else image)
            if not ok:
                raise StorageError(f"frame {fid}: cannot encode {ext}")
            data = buf.tobytes()
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
        line = {**meta, "file": f"frames/{name}", "received_ns": time.time_ns()}
        self._index.write(json.dumps(line, separators=(",", ":"), default=str) + "\n")
        self._index.flush()
        os.fsync(self._index.fileno())
        self.stored.add(fid)
        self.manifest["received_frames"] = len(self.stored)
        self._update_status()
        return True

    def _update_status(self) -> None:
        expected = self.manifest.get("expected_frames")
        received = len(self.stored)
        self.manifest["received_frames"] = received
        self.manifest["duplicates"] = self.duplicates
        if expected is not None and received >= expected:
            self.manifest["status"] = "complete"
        elif self.manifest.get("agent_state") in ("aborted", "faulted"):
            self.manifest["status"] = f"incomplete ({self.manifest['agent_state']})"
        else:
            self.manifest["status"] = "recording"

    @property
    def complete(self) -> bool:
        return self.manifest.get("status") == "complete"

    def save(self) -> None:
        with self._save_lock:
            write_json_atomic(self.path / MANIFEST, self.manifest)


class Recorder:
    def __init__(
        self,
        out_dir: Path,
        session: zenoh.Session,
        prefix: str = "phenorig",
        rig: str = "*",
        ack_period_s: float = 0.05,
        fifo_frames: int = 64,
    ):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.session = session
        self.prefix = prefix
        self.rig = rig
        self.ack_period_s = ack_period_s
        self.runs: dict[tuple[str, str], RunWriter] = {}
        self.completed: list[Path] = []
        self._pending_acks: dict[str, list[str]] = {}
        self._ack_pubs: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Condition()
        self.frames_stored = 0
        self.errors = 0
        self._frames = session.declare_subscriber(
            f"{prefix}/{rig}/frames/**", zenoh.handlers.FifoChannel(fifo_frames)
        )
        self._events = session.declare_subscriber(f"{prefix}/{rig}/events", zenoh.handlers.FifoChannel(1024))
        # agents watch this token: when a recorder (re)appears they re-send everything unacknowledged
        self.host_id = f"recorder-{uuid.uuid4().hex[:8]}"
        self._token = session.liveliness().declare_token(f"{prefix}/_host/{self.host_id}")
        self._threads = [
            threading.Thread(target=self._frame_loop, name="recorder-frames", daemon=True),
            threading.Thread(target=self._event_loop, name="recorder-events", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5.0)
        self._flush_acks()
        for sub in (self._frames, self._events, self._token):
            try:
                sub.undeclare()
            except Exception:
                pass
        for pub in self._ack_pubs.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        for w in self.runs.values():
            w.save()
            w.close()

    # -- runs ---------------------------------------------------------------------------------
    def _writer(self, rig: str, run_id: str) -> RunWriter:
        key = (rig, run_id)
        w = self.runs.get(key)
        if w is None:
            w = RunWriter(self.out, rig, run_id)
            self.runs[key] = w
            if "plan" not in w.manifest:
                self._fetch_plan(w)
        return w

    def _fetch_plan(self, w: RunWriter) -> None:
        """Joined a run late (or after a restart): ask the agent for the run's manifest."""
        try:
            info = call(self.session, Keys(self.prefix, w.rig), "run_info", {"run_id": w.run_id}, timeout=2.0)
            w.set_plan(info)
            if info.get("state"):
                w.set_agent_state(info["state"], {})
        except BusError as exc:
            log.warning("run manifest not available from the agent yet", run_id=w.run_id, error=str(exc))

    def wait_complete(self, count: int = 1, timeout: float = 60.0) -> list[Path]:
        end = time.monotonic() + timeout
        with self._done:
            while len(self.completed) < count and time.monotonic() < end:
                self._done.wait(min(0.2, max(0.0, end - time.monotonic())))
        return list(self.completed)

    def _mark_if_complete(self, w: RunWriter) -> None:
        if w.complete and w.path not in self.completed:
            w.save()
            log.info("run complete", rig=w.rig, run_id=w.run_id, frames=len(w.stored), path=str(w.path))
            with self._done:
                self.completed.append(w.path)
                self._done.notify_all()

    # -- loops --------------------------------------------------------------------------------
    def _frame_loop(self) -> None:
        last_ack = time.monotonic()
        last_save = time.monotonic()
        while not self._stop.is_set():
            sample = recv_timeout(self._frames.handler, 0.05)
            if sample is not None:
                self._on_frame(sample)
            now = time.monotonic()
            if now - last_ack >= self.ack_period_s:
                self._flush_acks()
                last_ack = now
            if now - last_save >= 0.5:
                with self._lock:
                    for w in list(self.runs.values()):
                        w.save()
                last_save = now

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            if sample.attachment is None:
                raise StorageError(f"frame on {sample.key_expr} has no metadata attachment")
            meta = json.loads(sample.attachment.to_bytes())
            payload = sample.payload.to_bytes()
            with self._lock:
                w = self._writer(meta["rig"], meta["run_id"])
                stored = w.store(meta, payload)
            # duplicates are acknowledged too: the agent re-sent because an ack was lost
            self._pending_acks.setdefault(meta["rig"], []).append(meta["frame_id"])
            if stored:
                self.frames_stored += 1
            self._mark_if_complete(w)
        except (StorageError, KeyError, ValueError, TypeError) as exc:
            self.errors += 1
            log.error(
                "frame rejected (not acknowledged; the agent will re-send)",
                key=str(sample.key_expr),
                error=str(exc),
            )

    def _flush_acks(self) -> None:
        for rig, ids in list(self._pending_acks.items()):
            if not ids:
                continue
            pub = self._ack_pubs.get(rig)
            if pub is None:
                pub = self.session.declare_publisher(
                    Keys(self.prefix, rig).ack, congestion_control=zenoh.CongestionControl.BLOCK
                )
                self._ack_pubs[rig] = pub
            pub.put(json.dumps({"frame_ids": ids}).encode())
            self._pending_acks[rig] = []

    def _event_loop(self) -> None:
        while not self._stop.is_set():
            sample = recv_timeout(self._events.handler, 0.1)
            if sample is None:
                continue
            try:
                event = json.loads(sample.payload.to_bytes())
                if event.get("type") != "state":
                    continue
                with self._lock:
                    w = self._writer(event["rig"], event["run_id"])
                    if "manifest" in event:
                        w.set_plan(event["manifest"])
                    w.set_agent_state(event["to"], event)
                    self._mark_if_complete(w)
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("bad event ignored", error=str(exc))
