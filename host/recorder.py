"""The host recorder: subscribes to agents' frames and events and writes recorded runs.

Lossless by construction: the frame subscriber uses a bounded FIFO channel, so a slow disk applies
back-pressure to the publisher (which blocks, its frames safe in the board's spool) instead of
dropping; every frame is verified against its checksum, de-duplicated by identity, written and fsynced
before it is acknowledged; a run is marked complete only when every expected frame is stored.

Each lane receives through host/frame_intake.py. By default each frame's checksum is checked in place
(``CHECK_WORKERS``); with workers a lane looks one frame ahead and checks on a worker while the next is
taken off the bus. Either way a frame is stored (and so acknowledged) only once its own check has
finished, and a bad checksum is refused in ``RunWriter.store`` as before.

Storage errors are a state, not a crash. When the output folder cannot store (disk full, I/O error,
read-only), the recorder stops acknowledging, withdraws its liveliness token (agents must not count a
host that cannot store; their spools keep the frames), publishes why on ``<prefix>/_host/<id>/status``
and probes the folder every ``storage_retry_s``; once a probe write succeeds it reopens its runs from
disk, declares its token again and the agents re-send everything unacknowledged. With
``exit_on_storage_error`` it sets ``fatal`` instead, for a supervisor that restarts it elsewhere.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog
import zenoh

from agent import codec, meta_json
from agent.bus import Keys, call, recv_timeout
from agent.errors import BusError, StorageError
from agent.fsutil import atomic_write
from host.frame_intake import FrameIntake, IncomingFrame, receive_lane
from host.runs import FRAMES_INDEX, MANIFEST, write_json_atomic
from host.storage_health import StorageHealth

log = structlog.get_logger("phenorig.recorder")

_EXT = {codec.PNG: ".png"}
# the temporary name agent/fsutil.atomic_write gives a file it has not yet renamed into place
_TORN_WRITE = re.compile(r".+\.[0-9a-f]{8}\.tmp")
# checksum workers the lanes hand a frame's check to while they take the next frame (0: every check in
# place). bench/throughput.py measures both: at idle on 2 cores, checks in place with the agent's put on
# its caller kept 0.96 of raw Zenoh's frames/s, a worker and a sender thread 0.85 (hand-overs cost more
# than the overlap gains); a host with cores to spare may set workers
CHECK_WORKERS = 0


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
        self.store_lock = threading.Lock()  # a rig's lane and the discovery lane may both hold a frame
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
        self._remove_torn_writes()
        self._repair_index()
        self._index = open(self.path / FRAMES_INDEX, "ab", buffering=0)

    def _remove_torn_writes(self) -> None:
        """Delete the temporary files of writes cut off by a crash (``atomic_write`` leaves
        ``<name>.<hex>.tmp``). Such a frame was never acknowledged, so the agent re-sends it; a leftover
        would otherwise sit in ``frames/`` for ever beside the frame's good copy."""
        torn = [
            p
            for folder in (self.path, self.path / "frames")
            for p in folder.iterdir()
            if p.is_file() and _TORN_WRITE.fullmatch(p.name)
        ]
        for p in torn:
            p.unlink(missing_ok=True)
        if torn:
            log.warning(
                "torn writes removed on reopen (their frames are re-sent)",
                run_id=self.run_id,
                step="reopen",
                files=sorted(p.name for p in torn),
            )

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
        atomic_write(index, "".join(g + "\n" for g in good))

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

    def store(
        self, meta: dict[str, Any], payload: bytes | memoryview, check: Callable[[], bool] | None = None
    ) -> bool:
        """Verify and write one frame. Returns False for a duplicate (already stored). ``check``: the
        checksum's verdict when it was started elsewhere (``IncomingFrame.matches``), waited for here."""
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
        try:
            # under the algorithm the metadata names (crc32c if none)
            matches = check() if check is not None else codec.verify(payload, meta)
        except StorageError as exc:  # an algorithm this host does not know
            self.rejected += 1
            raise StorageError(f"frame {fid}: {exc}") from exc
        if not matches:
            self.rejected += 1
            raise StorageError(
                f"frame {fid}: payload does not match its {codec.checksum_algorithm(meta)} checksum"
            )
        if self.manifest.get("expected_frames") is None and meta.get("expected_frames"):
            self.manifest["expected_frames"] = meta["expected_frames"]
            self.manifest.setdefault("plan_name", meta.get("plan"))
        name = _frame_file_name(meta)
        target = self.path / "frames" / name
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
        atomic_write(target, data)  # a failed write removes its half-written file
        received = time.time_ns()
        line = {**meta, "file": f"frames/{name}", "received_ns": received}
        if isinstance(meta.get("publish_ns"), int):
            # host clock minus the board's, plus the (small) transit time: a board without RTC whose clock
            # is wrong shows here as seconds or hours, frame by frame, where the host can correct it
            line["clock_offset_ns"] = received - meta["publish_ns"]
        self._append_index(meta_json.dumps(line) + b"\n")
        self.stored.add(fid)
        self._note_plant(meta)
        self.manifest["received_frames"] = len(self.stored)
        self._update_status()
        return True

    def _note_plant(self, meta: dict[str, Any]) -> None:
        """The plant each step shows (agent/capture/plant_identity.py), and the run's when they agree."""
        plant = meta.get("plant_id")
        if not isinstance(plant, str) or not plant:
            return
        by_step = self.manifest.setdefault("plant_ids", {})
        by_step[str(meta["step"])] = plant
        if meta.get("plant_id_source"):
            self.manifest["plant_id_source"] = meta["plant_id_source"]
        if len(set(by_step.values())) == 1:
            self.manifest["plant_id"] = plant
        else:
            self.manifest.pop("plant_id", None)  # several plants in one run: per step only

    def _append_index(self, data: bytes) -> None:
        """One fsynced index line; a failed write is cut back off so the next line starts clean."""
        fd = self._index.fileno()
        size = os.fstat(fd).st_size
        try:
            os.write(fd, data)
            os.fsync(fd)
        except OSError:
            try:
                os.ftruncate(fd, size)
            except OSError:
                pass  # the reopen after recovery repairs the index (a torn line is dropped)
            raise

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
        with self.store_lock, self._save_lock:  # never a manifest half-way through a frame's update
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
        storage_retry_s: float = 1.0,
        exit_on_storage_error: bool = False,
        rigs: list[str] | None = None,
        announce: bool = True,
    ):
        """``rig``: one rig id, or ``*`` for every rig under the prefix; ``rigs``: a list instead. Each
        rig gets its own lane (subscriber, bounded FIFO, thread): a rig whose frames arrive faster than
        they are stored is held back alone, the others keep recording. ``announce``: write a completion
        note for each complete run (host/facility/inbox.py), so ``host serve`` queues it at once."""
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
        self.storage_retry_s = storage_retry_s
        self.exit_on_storage_error = exit_on_storage_error
        self.health = StorageHealth(self.out)  # can the output folder store? (a state, not a crash)
        self.frames_refused = 0  # frames not stored (nor acknowledged) while storage was unusable
        self.fatal = False  # exit_on_storage_error and storage failed: the caller should exit non-zero
        self._largest_frame = 0
        self._intake = FrameIntake(workers=CHECK_WORKERS)  # shared by every lane
        self._refresh: set[tuple[str, str]] = set()  # runs to re-ask the agent about after recovery
        self.fifo_frames = fifo_frames
        self.rigs = list(rigs) if rigs else ([] if rig == "*" else [rig])
        self.announce = announce
        self._acks_lock = threading.Lock()
        self._lanes: dict[str, Any] = {}  # rig -> its frame subscriber
        self._lane_threads: list[threading.Thread] = []
        self.frames_by_rig: dict[str, int] = {}
        self._discovery = None
        if not self.rigs:  # every rig: frames of a rig without a lane yet come here, and open its lane
            self._discovery = session.declare_subscriber(
                f"{prefix}/*/frames/**", zenoh.handlers.FifoChannel(fifo_frames)
            )
        events = "*" if len(self.rigs) != 1 else self.rigs[0]
        self._events = session.declare_subscriber(
            f"{prefix}/{events}/events", zenoh.handlers.FifoChannel(1024)
        )
        # agents watch this token: when a recorder (re)appears they re-send everything unacknowledged
        self.host_id = f"recorder-{uuid.uuid4().hex[:8]}"
        self.status_key = f"{prefix}/_host/{self.host_id}/status"
        self._token_lock = threading.Lock()
        self._token: Any = None
        self._status_pub = session.declare_publisher(
            self.status_key, encoding=zenoh.Encoding.APPLICATION_JSON
        )
        # every lane before the token: an agent that sees the token re-sends at once, and a frame that
        # finds no subscriber yet is dropped by Zenoh and never acknowledged
        for r in self.rigs:
            self._open_lane(r)
        self._declare_token()
        self._threads = [
            threading.Thread(target=self._housekeeping_loop, name="recorder-housekeeping", daemon=True),
            threading.Thread(target=self._event_loop, name="recorder-events", daemon=True),
        ]
        if self._discovery is not None:
            self._threads.append(
                threading.Thread(target=self._discovery_loop, name="recorder-discovery", daemon=True)
            )
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads + self._lane_threads:
            t.join(5.0)
        self._intake.close()
        self._flush_acks()
        self._withdraw_token()
        subscribers = [*self._lanes.values(), self._discovery, self._events, self._status_pub]
        for sub in (s for s in subscribers if s is not None):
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
            try:
                w.save()
            except OSError as exc:
                log.error("manifest not saved at close", run_id=w.run_id, error=str(exc))
            w.close()

    # -- storage as a state -------------------------------------------------------------------
    def _declare_token(self) -> None:
        with self._token_lock:
            if self._token is None:
                self._token = self.session.liveliness().declare_token(f"{self.prefix}/_host/{self.host_id}")

    def _withdraw_token(self) -> None:
        with self._token_lock:
            token, self._token = self._token, None
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass

    @property
    def storing(self) -> bool:
        """True while the output folder can store (and the liveliness token is declared)."""
        return self.health.ok

    @property
    def storage_error(self) -> str | None:
        """Why the output folder cannot store, while it cannot."""
        return self.health.error

    def status(self) -> dict[str, Any]:
        return {
            "host_id": self.host_id,
            "time_ns": time.time_ns(),
            "state": "recording" if self.storing else "storage_unavailable",
            "reason": self.health.error,
            "since_ns": self.health.since_ns,
            "out": str(self.out),
            "free_bytes": self.health.free_bytes(),
            "frames_stored": self.frames_stored,
            "frames_by_rig": dict(self.frames_by_rig),
            "frames_refused": self.frames_refused,
            "storage_errors": self.health.failures,
        }

    def _publish_status(self) -> None:
        try:
            self._status_pub.put(json.dumps(self.status()).encode())
        except Exception as exc:
            log.warning("recorder status not published", error=str(exc))

    def _storage_failed(self, exc: OSError, where: str) -> None:
        """The folder cannot store: stop acknowledging, withdraw the token, say why."""
        if not self.health.fail(exc, where):
            return
        reason = self.health.error
        self._withdraw_token()
        self._drop_writers()  # no descriptor stays open on a failing disk (it can be remounted, repaired)
        log.error(
            "storage unusable: not acknowledging, liveliness withdrawn until it recovers",
            out=str(self.out),
            reason=reason,
            exit=self.exit_on_storage_error,
        )
        self._publish_status()
        if self.exit_on_storage_error:
            self.fatal = True

    def _probe_storage(self) -> bool:
        """Can the folder store two frames again? A changed cause is published at once."""
        was = self.health.error
        ok = self.health.probe(max(2 * self._largest_frame, 1 << 20))
        if not ok and self.health.error != was:
            self._publish_status()
        return ok

    def _drop_writers(self) -> None:
        """Close every open run; each is reopened from disk (and repaired there) by its next frame."""
        with self._lock:
            for key, w in list(self.runs.items()):
                # wait out a store in flight: the reopen removes temporary files it takes for torn
                try:
                    with w.store_lock:
                        w.close()
                except OSError:
                    pass
                self._refresh.add(key)  # its state events may be missed meanwhile: ask the agent then
            self.runs.clear()

    def _storage_recovered(self) -> None:
        """Take frames again: runs reopen from disk, the token is declared, agents re-send."""
        self._drop_writers()
        with self._lock:
            was = self.health.clear()
        log.info("storage usable again: recording, liveliness declared", out=str(self.out), was=was)
        self._declare_token()  # agents see the host (re)appear and re-send all they hold
        self._publish_status()

    # -- runs ---------------------------------------------------------------------------------
    def _writer(self, rig: str, run_id: str) -> RunWriter:
        key = (rig, run_id)
        w = self.runs.get(key)
        if w is None:
            w = RunWriter(self.out, rig, run_id)
            self.runs[key] = w
            if "plan" not in w.manifest or key in self._refresh:
                self._refresh.discard(key)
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
        if not w.complete:
            return
        with self._done:  # lanes, the discovery lane and the event thread all get here
            if w.path in self.completed:
                return
            w.save()
            self.completed.append(w.path)
            self._done.notify_all()
        log.info("run complete", rig=w.rig, run_id=w.run_id, frames=len(w.stored), path=str(w.path))
        if self.announce:
            self._announce(w)

    def _announce(self, w: RunWriter) -> None:
        """Tell ``host serve`` (after the manifest is saved); if the note cannot be written the run is
        still found by serve's scan, so this is a warning, not a storage failure."""
        from host.facility.inbox import announce

        try:
            note = announce(self.out, w.rig, w.run_id, w.path, len(w.stored))
            log.info("run announced", rig=w.rig, run_id=w.run_id, step="announce", note=str(note))
        except (OSError, ValueError) as exc:
            log.warning(
                "completion note not written: serve's scan will find the run", run_id=w.run_id, error=str(exc)
            )

    # -- loops --------------------------------------------------------------------------------
    def _open_lane(self, rig: str) -> None:
        """A rig's own subscriber, FIFO and thread. Declared before it is registered: a frame that
        arrives meanwhile reaches both lanes and is stored once (frames are de-duplicated by id)."""
        with self._lock:
            if rig in self._lanes:
                return
        sub = self.session.declare_subscriber(
            f"{self.prefix}/{rig}/frames/**", zenoh.handlers.FifoChannel(self.fifo_frames)
        )
        thread = threading.Thread(target=self._lane_loop, args=(sub,), name=f"recorder-{rig}", daemon=True)
        with self._lock:
            if rig in self._lanes:  # another thread opened it first
                sub.undeclare()
                return
            self._lanes[rig] = sub
            self._lane_threads.append(thread)
        thread.start()
        log.info("recording rig", rig=rig, prefix=self.prefix)

    def _lane_loop(self, sub: Any) -> None:
        receive_lane(sub.handler, self._intake, self._on_frame, self._refuse, self._stop)

    def _discovery_loop(self) -> None:
        """Frames of rigs that have no lane yet are stored here and open the rig's lane; frames of
        rigs with a lane are left to it (this FIFO drains fast, so no rig is held back by another)."""
        prefix_parts = len(self.prefix.split("/"))
        while not self._stop.is_set():
            sample = recv_timeout(self._discovery.handler, 0.05)
            if sample is None:
                continue
            rig = str(sample.key_expr).split("/")[prefix_parts]
            if rig in self._lanes:
                continue
            try:
                frame = self._intake.take(sample)
            except (StorageError, ValueError) as exc:
                self._refuse(sample, exc)
                continue
            self._on_frame(frame)
            self._open_lane(rig)

    def _housekeeping_loop(self) -> None:
        last_ack = last_save = last_probe = last_status = time.monotonic()
        while not self._stop.is_set():
            self._stop.wait(0.01)
            now = time.monotonic()
            if now - last_ack >= self.ack_period_s:
                self._flush_acks()
                last_ack = now
            if now - last_save >= 0.5 and self.storing:
                self._save_all()
                last_save = now
            if not self.storing and not self.fatal and now - last_probe >= self.storage_retry_s:
                last_probe = now
                if self._probe_storage():
                    self._storage_recovered()
            if now - last_status >= 1.0:
                self._publish_status()
                last_status = now

    def _save_all(self) -> None:
        try:
            with self._lock:
                for w in list(self.runs.values()):
                    w.save()
        except OSError as exc:
            self._storage_failed(exc, "saving a run manifest")

    def _refuse(self, sample: zenoh.Sample, exc: Exception) -> None:
        """A sample that is not a frame (no or bad metadata): not stored, not acknowledged."""
        self.errors += 1
        log.error(
            "frame rejected (not acknowledged; the agent will re-send)",
            key=str(sample.key_expr),
            error=str(exc),
        )

    def _on_frame(self, frame: IncomingFrame) -> None:
        """Store one frame taken off the bus (its checksum may still be running: ``store`` waits)."""
        meta, payload = frame.meta, frame.payload
        try:
            self._largest_frame = max(self._largest_frame, len(payload))
            if not self.storing:  # not stored, so not acknowledged: it stays in the agent's spool
                self.frames_refused += 1
                return
            with self._lock:
                w = self._writer(meta["rig"], meta["run_id"])
            with w.store_lock:  # rigs store in parallel, each run's frames one at a time
                stored = w.store(meta, payload, frame.matches)
            # duplicates are acknowledged too: the agent re-sent because an ack was lost
            with self._acks_lock:
                self._pending_acks.setdefault(meta["rig"], []).append(meta["frame_id"])
                if stored:
                    self.frames_stored += 1
                    self.frames_by_rig[meta["rig"]] = self.frames_by_rig.get(meta["rig"], 0) + 1
            self._mark_if_complete(w)
        except (StorageError, KeyError, ValueError, TypeError) as exc:
            self.errors += 1
            log.error(
                "frame rejected (not acknowledged; the agent will re-send)", key=frame.key, error=str(exc)
            )
        except OSError as exc:  # the folder, not the frame: ENOSPC, EIO, EROFS ...
            self.frames_refused += 1
            self._storage_failed(exc, f"storing frame {frame.key}")

    def _flush_acks(self) -> None:
        with self._acks_lock:
            batches = [(rig, ids) for rig, ids in self._pending_acks.items() if ids]
            self._pending_acks = {}
        for rig, ids in batches:
            pub = self._ack_pubs.get(rig)
            if pub is None:
                pub = self.session.declare_publisher(
                    Keys(self.prefix, rig).ack, congestion_control=zenoh.CongestionControl.BLOCK
                )
                self._ack_pubs[rig] = pub
            pub.put(json.dumps({"frame_ids": ids}).encode())

    def _event_loop(self) -> None:
        while not self._stop.is_set():
            sample = recv_timeout(self._events.handler, 0.1)
            if sample is None:
                continue
            try:
                event = json.loads(sample.payload.to_bytes())
                if event.get("type") != "state" or (self.rigs and event.get("rig") not in self.rigs):
                    continue
                if not self.storing:
                    continue  # the run's state is asked for again when storage recovers
                with self._lock:
                    w = self._writer(event["rig"], event["run_id"])
                    if "manifest" in event:
                        w.set_plan(event["manifest"])
                    w.set_agent_state(event["to"], event)
                    self._mark_if_complete(w)
            except StorageError as exc:
                log.warning("bad event ignored", error=str(exc))
            except OSError as exc:
                self._storage_failed(exc, "saving a run manifest")
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("bad event ignored", error=str(exc))
