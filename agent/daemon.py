"""The agent daemon: devices, one Zenoh session, liveliness, status, commands and the run engine."""

from __future__ import annotations

import hashlib
import json
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog
import zenoh

from agent.board import BoardMonitor
from agent.bus import Keys, open_session, serve_commands
from agent.capture.engine import ConditionSuspender, RunEngine, SpoolSuspender, Suspender
from agent.capture.folder_lock import lock_storage
from agent.capture.journal import Journal
from agent.capture.plans import Schedule
from agent.capture.schedule import Scheduler
from agent.capture.spool import Spool
from agent.commands import CommandRouter
from agent.config import RigConfig
from agent.device_commands import specs_of
from agent.drivers.base import MOTION_ROLES, CameraSettings, Devices, Role, Trigger, role_of
from agent.drivers.registry import build_devices
from agent.publisher import FramePublisher

if TYPE_CHECKING:
    from agent.web.server import WebServer

log = structlog.get_logger("phenorig.agent")


def config_digest(source: str) -> str | None:
    """SHA-256 of the rig file, so a recorded run says exactly which configuration made it."""
    try:
        return hashlib.sha256(Path(source).read_bytes()).hexdigest()
    except OSError:
        return None


def host_alive_key(prefix: str) -> str:
    """Liveliness tokens of host recorders (``<prefix>/_host/<id>``; rig ids cannot start with '_')."""
    return f"{prefix}/_host"


class Agent:
    """The daemon. Nothing is lost: runs are journaled and resumed on start-up (``resume_on_start``;
    otherwise restored paused, for the ``resume`` command), frames stay in the spool until acknowledged
    and are re-sent when a host (re)appears and when an acknowledgement is overdue."""

    def __init__(
        self,
        config: RigConfig,
        resume_on_start: bool | None = None,
        resend_after_s: float | None = None,
        host_unreachable_limit_s: float | None = None,
    ):
        """The keyword arguments override the config's ``[engine]`` section (tests use them)."""
        self.config = config
        eng = config.engine
        self.resume_on_start = eng.resume_on_start if resume_on_start is None else resume_on_start
        self.resend_after_s = eng.resend_after_s if resend_after_s is None else resend_after_s
        self.host_unreachable_limit_s = (
            eng.host_unreachable_limit_s if host_unreachable_limit_s is None else host_unreachable_limit_s
        )
        self.hosts: set[str] = set()
        self.host_lost_at: float | None = time.monotonic()
        self.last_ack_at: float | None = None
        self.scheduler: Scheduler | None = None
        self._forward_wake = threading.Event()
        self._forward_thread: threading.Thread | None = None
        self.keys = Keys(config.zenoh.prefix, config.rig.id)
        self.devices: Devices = {}
        self.session: zenoh.Session | None = None
        self.started_ns = time.time_ns()
        self.config_digest = config_digest(config.source)
        self._stop = threading.Event()
        self._status_thread: threading.Thread | None = None
        self._status_at = time.monotonic()
        self._declared: list[Any] = []
        self.runs: dict[str, dict[str, Any]] = {}
        self.events: list[dict[str, Any]] = []  # recent events, for status pages
        self._event_listeners: list[Any] = []
        # what start() opens (storage, bus, engine): None until then, and after a failed start
        self.spool: Spool | None = None
        self.journal: Journal | None = None
        self.board: BoardMonitor | None = None
        self.publisher: FramePublisher | None = None
        self.spool_suspender: SpoolSuspender | None = None
        self.engine: RunEngine | None = None
        self.web: WebServer | None = None
        self._status_pub: Any = None
        self._event_pub: Any = None
        # the one validation path of every door (Zenoh, HTTP, the scheduler)
        self.router = CommandRouter(self)

    # -- lifecycle ----------------------------------------------------------------------------
    def open_devices(self) -> None:
        self.devices = build_devices(self.config)
        for name, dev in self.devices.items():
            structlog.contextvars.bind_contextvars(device=name)
            try:
                dev.open()
                log.info("device open", driver=self.config.devices[name].driver)
            except Exception:
                self._close_devices()
                raise
            finally:
                structlog.contextvars.unbind_contextvars("device")

    def start(self) -> None:
        structlog.contextvars.bind_contextvars(rig=self.config.rig.id)
        lock_storage(self.config.storage.spool_dir, self.config.storage.journal_dir, self.config.rig.id)
        self.open_devices()
        try:
            self.session = open_session(self.config.zenoh)
        except Exception:
            self._close_devices()
            raise
        storage = self.config.storage
        try:
            self.spool = Spool(storage.spool_dir / self.config.rig.id, int(storage.spool_max_mb * 1e6))
            self.journal = Journal(storage.journal_dir / self.config.rig.id)
        except Exception:
            self._close_devices()
            self.session.close()
            raise
        self.board = BoardMonitor(storage.spool_dir)
        self.publisher = FramePublisher(self.session, self.keys, self.spool, self.config.publish)
        self.publisher.on_ack.append(self._on_ack)
        self.spool_suspender = SpoolSuspender(self.spool)
        suspenders: list[Suspender] = [self.spool_suspender]
        if self.host_unreachable_limit_s is not None:
            suspenders.append(ConditionSuspender("host", self._host_unreachable))
        self.engine = RunEngine(
            self.config.rig.id,
            self.devices,
            self.publisher.publish_frameset,
            self.publish_event,
            journal=self.journal,
            suspenders=suspenders,
            grab_timeout_s=self.config.engine.grab_timeout_s,
            camera_retries=self.config.engine.camera_retries,
            pipeline=self.config.engine.pipeline,
        )
        self._status_pub = self.session.declare_publisher(
            self.keys.status,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._event_pub = self.session.declare_publisher(
            self.keys.events,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._declared += [self._status_pub, self._event_pub]
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive))
        self._declared.append(serve_commands(self.session, self.keys, self.router))
        self._declared.append(
            self.session.liveliness().declare_subscriber(
                f"{host_alive_key(self.config.zenoh.prefix)}/**", self._on_host_token, history=True
            )
        )
        self._status_thread = threading.Thread(target=self._status_loop, name="status", daemon=True)
        self._status_thread.start()
        self._forward_thread = threading.Thread(target=self._forward_loop, name="forward", daemon=True)
        self._forward_thread.start()
        if self.config.web.enabled:
            from agent.web.server import WebServer  # only rigs with the phone page pay for it

            self.web = WebServer(self)
            self.web.start()
        if len(self.spool):
            log.info("spool holds unacknowledged frames from before", frames=len(self.spool))
            self.publisher.resend_pending()
        self._restore_runs()
        self._start_scheduler()
        log.info("agent started", key_base=self.keys.base, devices=list(self.devices))

    # -- nothing lost: journal, spool, re-sending ---------------------------------------------
    def _restore_runs(self) -> None:
        """Resume the run the journal says was unfinished; torn spool entries are reported and their
        steps re-captured."""
        torn = list(self.spool.torn)
        for entry in torn:
            self.publish_event(
                {"type": "torn", "rig": self.config.rig.id, **entry.to_dict(), "time_ns": time.time_ns()}
            )
        self.journal.prune()
        unfinished = self.journal.unfinished()
        if not unfinished:
            return
        *older, latest = unfinished
        for run in older:  # one run at a time: only the latest can carry on
            rj = self.journal.reopen(run.run_id)
            rj.state("aborted", reason=f"superseded by unfinished run {latest.run_id}")
            rj.close()
            log.warning("older unfinished run closed as aborted", run_id=run.run_id)
        redo = sorted(e.step for e in torn if e.run_id == latest.run_id and e.step is not None)
        for step in redo:
            latest.completed_steps.discard(step)
        if redo:
            log.warning("re-capturing steps whose spooled frames were torn", run_id=latest.run_id, steps=redo)
        run = self.engine.restore(latest, auto_resume=self.resume_on_start)
        if run is not None:
            log.info(
                "journaled run restored",
                run_id=run.run_id,
                from_step=run.next_step,
                steps=len(run.steps),
                state=run.state.value,
            )

    def _start_scheduler(self) -> None:
        schedules = {n: p for n, p in self.config.plans.items() if isinstance(p, Schedule)}
        if not schedules:
            return
        # that each schedule names a plan is checked with the rig file (agent.config), not here
        hold = self.board.clock_hold if self.config.engine.schedules_wait_for_clock else (lambda: None)
        self.scheduler = Scheduler(
            schedules,
            self.journal.root / "schedules.json",
            self._start_scheduled,
            self.engine.busy,
            hold=hold,
        )
        self.scheduler.start()

    def _on_host_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self.hosts.add(key)
            self.host_lost_at = None
            log.info("host present", host=key)
            self._forward_wake.set()  # a (re)connected host: send it everything unacknowledged
        else:
            self.hosts.discard(key)
            if not self.hosts:
                self.host_lost_at = time.monotonic()
            log.info("host gone", host=key)

    def _on_ack(self, removed: int) -> None:
        self.last_ack_at = time.monotonic()
        if removed:
            self.engine.wake()  # a suspended run re-checks its suspenders now

    def _host_unreachable(self) -> str | None:
        lost = self.host_lost_at
        if lost is not None and time.monotonic() - lost > self.host_unreachable_limit_s:
            return f"no host recorder for {time.monotonic() - lost:.0f} s"
        return None

    def _forward_loop(self) -> None:
        """Re-send unacknowledged frames: all of them when a host appears, overdue ones periodically."""
        while not self._stop.is_set():
            woke = self._forward_wake.wait(1.0)
            if self._stop.is_set():
                return
            try:
                if woke:
                    self._forward_wake.clear()
                    time.sleep(0.2)  # let the new host's subscriptions propagate before sending
                    self.publisher.resend_pending()
                elif len(self.spool) and (
                    self.hosts or (self.last_ack_at is not None and time.monotonic() - self.last_ack_at < 60)
                ):
                    self.publisher.resend_pending(older_than_s=self.resend_after_s)
            except Exception as exc:
                log.warning("re-sending failed", error=str(exc))

    def shutdown(self) -> None:
        """Stop the run, make every device safe, close everything. Safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self.scheduler is not None:
            self.scheduler.stop()
        if self.engine is not None and self.engine.busy():
            # interrupted, not aborted: the journal keeps the run resumable after the restart
            self.engine.interrupt("agent shutting down", timeout=10.0)
        if self._forward_thread is not None:
            self._forward_wake.set()
            self._forward_thread.join(2.0)
        if self.web is not None:
            self.web.stop()
        self._close_devices()
        if self._status_thread is not None:
            self._status_thread.join(2.0)
        if self.session is not None:
            if self.publisher is not None:
                self.publisher.close()
            for d in reversed(self._declared):
                try:
                    d.undeclare()
                except Exception:
                    pass
            self.session.close()
            self.session = None
        log.info("agent stopped")

    def _close_devices(self) -> None:
        """Safe, then closed; twice is harmless (a failed start-up closes, then shutdown() does)."""
        for dev in self.devices.values():
            for step in (dev.safe, dev.close):
                try:
                    step()
                except Exception as exc:
                    log.warning("device close failed", device=dev.name, step=step.__name__, error=str(exc))

    # -- status and events --------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        run = self.engine.status() if self.engine is not None else None
        return {
            "rig": self.config.rig.id,
            "time_ns": time.time_ns(),
            "uptime_s": round((time.time_ns() - self.started_ns) / 1e9, 3),
            "state": run["state"]
            if run and run["state"] in ("running", "pausing", "paused", "aborting")
            else "idle",
            "run": run,
            "devices": {name: self._health(dev) for name, dev in self.devices.items()},
            "spool": self.spool.status() if self.spool is not None else None,
            "suspended_by": run.get("suspended_by") if run else None,
            "progress": None
            if not run
            else {k: run[k] for k in ("step", "steps", "percent", "elapsed_s", "remaining_s")},
            "hosts": len(self.hosts),
            "schedules": self.scheduler.status() if self.scheduler else {},
            "plans": sorted(self.config.plans),
            "board": self.board.last if self.board is not None else None,
        }

    @staticmethod
    def _health(dev: Any) -> dict[str, Any]:
        try:
            h = dev.health()
        except Exception as exc:
            h = {"ok": False, "error": str(exc)}
        h["role"] = role_of(dev)
        h["commands"] = [spec.name for spec in specs_of(dev)]  # agent.device_commands
        if role_of(dev) in MOTION_ROLES:
            try:
                h["pose"] = dev.pose()
            except Exception as exc:
                h["pose_error"] = str(exc)
        return h

    def _status_loop(self) -> None:
        period = self.config.publish.status_period_s
        while not self._stop.wait(period):
            try:
                _, board_events = self.board.sample()
                for event in board_events:  # clock sync changes, USB devices appearing/re-enumerating
                    self.publish_event(event)
                self._status_pub.put(json.dumps(self.status(), default=str).encode())
                self._status_at = time.monotonic()
            except Exception as exc:
                log.warning("status publication failed", error=str(exc))

    def health_check(self) -> tuple[bool, str]:
        """What the service watchdog asks before each ping: are the agent's own loops still running?"""
        for name, thread in (("status", self._status_thread), ("forward", self._forward_thread)):
            if thread is None or not thread.is_alive():
                return False, f"{name} thread not running"
        late = time.monotonic() - self._status_at
        if late > max(10.0, 5 * self.config.publish.status_period_s):
            return False, f"no status published for {late:.0f} s"
        return True, ""

    def publish_event(self, event: dict[str, Any]) -> None:
        if event.get("type") == "state" and "manifest" in event:
            event["manifest"].update(
                rig=self.config.rig.id, config_source=self.config.source, config_digest=self.config_digest
            )
            self.runs[event["run_id"]] = dict(event["manifest"])
        if event.get("type") == "state":
            self.runs.setdefault(event["run_id"], {})["state"] = event["to"]
        self.events.append(event)
        del self.events[:-200]
        for listener in list(self._event_listeners):
            listener(event)
        if self.session is not None:
            self._event_pub.put(json.dumps(event, default=str).encode())

    def add_event_listener(self, fn: Any) -> None:
        self._event_listeners.append(fn)

    def wait_acknowledged(self, run_id: str, timeout: float) -> bool:
        """Wait until the host has acknowledged every frame of a run (nothing left in the spool)."""
        end = time.monotonic() + timeout
        last_resend = time.monotonic()
        while time.monotonic() < end:
            if not any(True for _ in self.spool.pending(run_id)):
                return True
            if time.monotonic() - last_resend > 3.0:  # a frame may have been missed: send again
                self.publisher.resend_pending(run_id)
                last_resend = time.monotonic()
            time.sleep(0.05)
        return False

    # -- commands (called by the command router) ----------------------------------------------
    def plans(self) -> dict[str, Any]:
        return {name: spec.model_dump(mode="json") for name, spec in self.config.plans.items()}

    def _start_scheduled(self, name: str, params: dict[str, Any]) -> dict[str, Any]:
        """A schedule's slot starts its plan through the router, checked like any other start."""
        return self.router("start", {"plan": name, "params": params})

    # The methods below are called by ``agent.commands.CommandRouter`` once it has validated the
    # arguments against the rig (the plan, schedule, run or device exists and is of the right kind,
    # no run in the way): that is the one validation path, so they do not check again.
    def start_plan(self, name: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        spec = self.config.plans[name]
        if params:
            spec = spec.with_params(params)
        if isinstance(spec, Schedule):
            return {"schedule": name, **self.scheduler.activate(name)}
        run = self.engine.start(name, spec)
        return run.progress()

    def set_schedule(self, name: str, active: bool) -> dict[str, Any]:
        """Turn a schedule on or off (kept across reboots)."""
        return {"schedule": name, **self.scheduler.activate(name, active)}

    def run_info(self, run_id: str) -> dict[str, Any]:
        return self.runs[run_id]

    def camera_settings(self, camera: str, values: dict[str, Any]) -> dict[str, Any]:
        cam = self.devices[camera]
        if not values:
            return cam.settings().to_dict()
        return cam.configure(CameraSettings(**values)).to_dict()  # a refusal names the camera

    def test_trigger(self, cameras: list[str] | None) -> dict[str, Any]:
        """A test capture outside any run: grabs and previews, records nothing."""
        names = cameras or self.config.devices_with_role(Role.CAMERA)
        trigger = Trigger(trigger_id=f"test:{time.time_ns()}", requested_ns=time.time_ns())
        out = {}
        for name in names:
            cam = self.devices[name]
            fs = cam.grab(trigger, timeout=10.0)
            for frame in fs.frames.values():
                self.publisher.preview(name, frame.image)
                self.publisher._last_preview.pop(name, None)
            out[name] = {"trigger_id": fs.trigger_id, "streams": list(fs.frames), "settings": fs.settings}
        return out

    def move(
        self,
        device: str,
        angle_deg: float | None = None,
        x: float | None = None,
        y: float | None = None,
        z: float | None = None,
        relative: bool = False,
    ) -> dict[str, Any]:
        dev = self.devices[device]
        if role_of(dev) == Role.TURNTABLE:
            target = dev.angle() + angle_deg if relative else angle_deg
            dev.rotate_to(target)
        else:
            if relative:
                px, py, pz = dev.position()
                x, y, z = (None if v is None else p + v for v, p in ((x, px), (y, py), (z, pz)))
            dev.move_to(x, y, z)
        return dev.pose()

    def home(self, device: str) -> dict[str, Any]:
        dev = self.devices[device]
        dev.home()
        return dev.pose()
