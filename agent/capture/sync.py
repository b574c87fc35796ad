"""Trigger groups: cameras that fire together, strobe timing, and assembling their frame sets.

Two ways a group's frames belong together:

- **hardware trigger** (strobe controller lines, OAK FSIN): every camera exposes on the same electrical
  pulse and tags its frame with that trigger's id; frame sets are joined by trigger id and never by
  time. ``TriggerAssembler`` collects them as they arrive and gives up on an id once newer ones have
  completed.
- **software / free-run**: cameras are started together but expose independently; frames are paired by
  capture timestamp within ``tolerance_ms`` and the measured skew is recorded. ``TimestampPairer``
  does this for streams, ``TriggerGroup.assemble`` for one synchronous grab.

``strobe_timing`` computes the pulse that covers every member's exposure (trigger-to-exposure latency
plus exposure, plus a margin for jitter) and refuses, with ``LimitError``, what the strobe cannot give.

How the engine uses it per step (see ``fire_group``)::

    group = TriggerGroup(spec)                                   # once per run
    timing = group.strobe_timing({c: cams[c].settings().exposure_us for c in spec.cameras},
                                 rate_hz=plan_rate, strobe=strobe_limits)   # LimitError -> refuse the plan
    grouped = fire_group(group, cams, trigger, timeout, strobe=strobe_dev, timing=timing)
    for fs in grouped.framesets.values(): sink(run, step, fs, pose)     # fs.extra["sync"] has the skew
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Literal

import structlog
from pydantic import BaseModel, ConfigDict, Field, model_validator

from agent.drivers.base import FrameSet, Trigger
from agent.errors import DeviceError, DeviceTimeout, LimitError, ProtocolError

log = structlog.get_logger("phenorig.sync")


class TriggerGroupSpec(BaseModel):
    """One trigger group of a rig (a config section or built by the engine from a plan)."""

    model_config = ConfigDict(extra="forbid")
    name: str = "group"
    cameras: list[str] = Field(min_length=1)
    mode: Literal["hardware", "software"] = "software"
    tolerance_ms: float = Field(default=5.0, gt=0, le=1000, description="max timestamp skew (software mode)")
    strobe: str | None = None
    latency_us: dict[str, float] = Field(
        default_factory=dict, description="trigger-to-exposure-start delay per camera"
    )
    jitter_us: float = Field(default=20.0, ge=0, le=100_000, description="margin each side of the exposures")

    @model_validator(mode="after")
    def _known_cameras(self) -> TriggerGroupSpec:
        unknown = sorted(set(self.latency_us) - set(self.cameras))
        if unknown:
            raise ValueError(f"latency_us names cameras not in the group: {unknown}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError("a camera is listed twice")
        return self


@dataclass(frozen=True)
class StrobeLimits:
    """What an LED driver can deliver (from its datasheet or the strobe device's options)."""

    name: str = "strobe"
    max_pulse_us: float = 10_000.0
    min_pulse_us: float = 1.0
    max_delay_us: float = 100_000.0
    max_duty: float = 0.10
    rearm_us: float = 50.0  # minimum off time between two pulses

    @classmethod
    def of(cls, strobe: Any) -> StrobeLimits:
        """Limits from a strobe device's options where it states them (sim.strobe, mcu.strobe ...)."""
        opts = getattr(strobe, "options", None)
        values = {
            k: getattr(opts, k)
            for k in ("max_pulse_us", "min_pulse_us", "max_delay_us", "max_duty", "rearm_us")
            if hasattr(opts, k)
        }
        return cls(name=getattr(strobe, "name", "strobe"), **values)


@dataclass(frozen=True)
class StrobeTiming:
    pulse_us: float
    delay_us: float  # from the trigger edge to the start of the pulse
    exposure_window_us: tuple[float, float]  # union of the members' exposures, from the trigger edge
    duty: float  # at the requested rate (0 when the rate is not given)


def strobe_timing(
    exposures_us: dict[str, float],
    latency_us: dict[str, float] | None = None,
    *,
    jitter_us: float = 20.0,
    rate_hz: float | None = None,
    limits: StrobeLimits = StrobeLimits(),
) -> StrobeTiming:
    """The pulse that lights every camera's whole exposure, or ``LimitError`` if the strobe cannot."""
    if not exposures_us:
        raise LimitError(limits.name, "no camera exposures to cover")
    latency_us = latency_us or {}
    for cam, exposure in exposures_us.items():
        if exposure is None or exposure <= 0:
            raise LimitError(limits.name, f"camera {cam} has no manual exposure; a strobe needs one")
    start = min(latency_us.get(c, 0.0) for c in exposures_us)
    end = max(latency_us.get(c, 0.0) + e for c, e in exposures_us.items())
    delay = max(0.0, start - jitter_us)
    pulse = end + jitter_us - delay
    if pulse > limits.max_pulse_us:
        raise LimitError(
            limits.name,
            f"exposures need a {pulse:.0f} us pulse; the strobe gives at most {limits.max_pulse_us:.0f} us",
        )
    pulse = max(pulse, limits.min_pulse_us)
    if delay > limits.max_delay_us:
        raise LimitError(
            limits.name, f"pulse delay {delay:.0f} us exceeds the strobe's {limits.max_delay_us:.0f} us"
        )
    duty = 0.0
    if rate_hz is not None:
        period_us = 1e6 / rate_hz
        if delay + pulse + limits.rearm_us > period_us:
            raise LimitError(
                limits.name,
                f"at {rate_hz:g} Hz the period is {period_us:.0f} us, shorter than "
                f"delay + pulse + re-arm ({delay + pulse + limits.rearm_us:.0f} us)",
            )
        duty = pulse / period_us
        if duty > limits.max_duty:
            raise LimitError(
                limits.name,
                f"{pulse:.0f} us at {rate_hz:g} Hz is a {duty:.1%} duty cycle; the LED "
                f"driver is rated for {limits.max_duty:.0%}",
            )
    return StrobeTiming(pulse_us=pulse, delay_us=delay, exposure_window_us=(start, end), duty=duty)


@dataclass
class GroupFrameSet:
    """The frame sets of one trigger of a group, with how they were matched."""

    group: str
    trigger_id: str
    mode: str
    framesets: dict[str, FrameSet]
    skew_ns: int = 0  # largest capture-time difference between members

    def annotate(self, tolerance_ns: int | None = None) -> None:
        """Record the match in every member's metadata (the publisher copies ``extra`` into each frame)."""
        for fs in self.framesets.values():
            fs.extra["sync"] = {
                "group": self.group,
                "mode": self.mode,
                "skew_ns": int(self.skew_ns),
                "tolerance_ns": tolerance_ns,
                "members": sorted(self.framesets),
            }


def capture_ns_of(fs: FrameSet) -> int:
    """A frame set's capture time: the mean of its streams (they share a trigger inside one camera)."""
    times = [f.capture_ns for f in fs.frames.values()]
    return int(sum(times) // len(times))


def skew_of(framesets: dict[str, FrameSet] | list[FrameSet]) -> int:
    values = framesets.values() if isinstance(framesets, dict) else framesets
    times = [capture_ns_of(fs) for fs in values]
    return max(times) - min(times) if times else 0


class TriggerGroup:
    def __init__(self, spec: TriggerGroupSpec):
        self.spec = spec
        self.tolerance_ns = int(spec.tolerance_ms * 1e6)
        self.matched = 0
        self.rejected = 0
        self.max_skew_ns = 0

    @property
    def name(self) -> str:
        return self.spec.name

    def strobe_timing(
        self,
        exposures_us: dict[str, float],
        rate_hz: float | None = None,
        limits: StrobeLimits = StrobeLimits(),
    ) -> StrobeTiming:
        missing = sorted(set(self.spec.cameras) - set(exposures_us))
        if missing:
            raise LimitError(limits.name, f"no exposure given for {missing}")
        return strobe_timing(
            {c: exposures_us[c] for c in self.spec.cameras},
            self.spec.latency_us,
            jitter_us=self.spec.jitter_us,
            rate_hz=rate_hz,
            limits=limits,
        )

    def assemble(self, framesets: list[FrameSet], trigger: Trigger) -> GroupFrameSet:
        """Join one grab of every member. Hardware: all must carry the trigger's id. Software: their
        capture times must lie within the tolerance (else ``DeviceTimeout``: the engine retries)."""
        by_cam = {fs.camera: fs for fs in framesets}
        missing = sorted(set(self.spec.cameras) - set(by_cam))
        if missing:
            raise DeviceError(self.name, f"no frame set from {missing}")
        if self.spec.mode == "hardware":
            wrong = {c: fs.trigger_id for c, fs in by_cam.items() if fs.trigger_id != trigger.trigger_id}
            if wrong:
                self.rejected += 1
                raise ProtocolError(
                    self.name, f"frames of trigger {trigger.trigger_id} came with other ids: {wrong}"
                )
        skew = skew_of(by_cam)
        if self.spec.mode == "software" and skew > self.tolerance_ns:
            self.rejected += 1
            raise DeviceTimeout(
                self.name, f"frames {skew / 1e6:.2f} ms apart, tolerance {self.spec.tolerance_ms:g} ms"
            )
        self.matched += 1
        self.max_skew_ns = max(self.max_skew_ns, skew)
        out = GroupFrameSet(
            self.name, trigger.trigger_id, self.spec.mode, {c: by_cam[c] for c in self.spec.cameras}, skew
        )
        out.annotate(self.tolerance_ns if self.spec.mode == "software" else None)
        return out

    def health(self) -> dict[str, Any]:
        return {
            "group": self.name,
            "mode": self.spec.mode,
            "matched": self.matched,
            "rejected": self.rejected,
            "max_skew_ms": self.max_skew_ns / 1e6,
        }


def fire_group(
    group: TriggerGroup,
    cameras: dict[str, Any],
    trigger: Trigger,
    timeout: float,
    *,
    strobe: Any = None,
    timing: StrobeTiming | None = None,
) -> GroupFrameSet:
    """Fire a group once: strobe pulse (which also drives hardware trigger lines), then every member's
    grab at the same time on its own thread, then assembly. The first member error is raised."""
    results: dict[str, FrameSet] = {}
    errors: dict[str, BaseException] = {}

    def grab(name: str) -> None:
        try:
            results[name] = cameras[name].grab(trigger, timeout=timeout)
        except BaseException as exc:  # reported below, on the caller's thread
            errors[name] = exc

    threads = [
        threading.Thread(target=grab, args=(n,), name=f"grab-{n}", daemon=True) for n in group.spec.cameras
    ]
    if group.spec.mode == "hardware":
        for t in threads:  # armed first: each camera waits for the pulse on its trigger line
            t.start()
    if strobe is not None:
        if timing is None:
            raise LimitError(getattr(strobe, "name", "strobe"), "strobe fired without a computed timing")
        strobe.fire(trigger, pulse_us=timing.pulse_us, delay_us=timing.delay_us, timeout=timeout)
    if group.spec.mode == "software":
        for t in threads:  # software trigger: every camera takes its next frame, all started together
            t.start()
    for t in threads:
        t.join(timeout + 1.0)
    if errors:
        name, exc = next(iter(errors.items()))
        raise exc
    stuck = sorted(set(group.spec.cameras) - set(results))
    if stuck:
        raise DeviceTimeout(group.name, f"{stuck} did not return within {timeout:.2f} s")
    return group.assemble(list(results.values()), trigger)


@dataclass
class PairerStats:
    paired: int = 0
    unmatched_dropped: dict[str, int] = field(default_factory=dict)
    max_skew_ns: int = 0


class TimestampPairer:
    """Pairs free-running streams of several cameras by capture time (software mode).

    ``add(frameset)`` returns a ``GroupFrameSet`` whenever every camera has a frame within the tolerance
    of the others. A frame that can no longer find partners (the others have moved past it by more than
    the tolerance) is dropped and counted per camera."""

    def __init__(self, spec: TriggerGroupSpec, max_buffer: int = 8):
        self.spec = spec
        self.tolerance_ns = int(spec.tolerance_ms * 1e6)
        self.buffers: dict[str, list[FrameSet]] = {c: [] for c in spec.cameras}
        self.max_buffer = max_buffer
        self.stats = PairerStats(unmatched_dropped={c: 0 for c in spec.cameras})
        self._count = 0

    def add(self, fs: FrameSet) -> GroupFrameSet | None:
        if fs.camera not in self.buffers:
            raise DeviceError(self.spec.name, f"camera {fs.camera} is not in trigger group {self.spec.name}")
        buf = self.buffers[fs.camera]
        epoch = fs.extra.get("connection_epoch")
        if epoch is not None:  # the camera reconnected: its frames of the old connection pair with nothing
            old = [f for f in buf if f.extra.get("connection_epoch", epoch) != epoch]
            for f in old:
                buf.remove(f)
            self.stats.unmatched_dropped[fs.camera] += len(old)
        buf.append(fs)
        buf.sort(key=capture_ns_of)
        if len(buf) > self.max_buffer:
            buf.pop(0)
            self.stats.unmatched_dropped[fs.camera] += 1
        return self._match()

    def _match(self) -> GroupFrameSet | None:
        while all(self.buffers.values()):
            heads = {c: b[0] for c, b in self.buffers.items()}
            times = {c: capture_ns_of(f) for c, f in heads.items()}
            newest = max(times.values())
            # the oldest head cannot pair with anything if it is more than the tolerance before the newest head
            oldest_cam = min(times, key=times.get)
            if newest - times[oldest_cam] > self.tolerance_ns:
                self.buffers[oldest_cam].pop(0)
                self.stats.unmatched_dropped[oldest_cam] += 1
                continue
            for c in self.buffers:
                self.buffers[c].pop(0)
            skew = newest - times[oldest_cam]
            self.stats.paired += 1
            self.stats.max_skew_ns = max(self.stats.max_skew_ns, skew)
            self._count += 1
            out = GroupFrameSet(self.spec.name, f"{self.spec.name}:{self._count}", "timestamp", heads, skew)
            out.annotate(self.tolerance_ns)
            return out
        return None


class TriggerAssembler:
    """Joins hardware-triggered frame sets that arrive one camera at a time, by trigger id only.

    An id is complete when every member has delivered it. Incomplete ids older than ``max_pending``
    newer ones are given up (counted in ``incomplete``), so a camera that missed one pulse cannot shift
    every later pairing: frames of different pulses are never joined."""

    def __init__(self, spec: TriggerGroupSpec, max_pending: int = 4):
        self.spec = spec
        self.max_pending = max_pending
        self.pending: OrderedDict[str, dict[str, FrameSet]] = OrderedDict()
        self.completed = 0
        self.incomplete = 0
        self.duplicates = 0

    def add(self, fs: FrameSet) -> GroupFrameSet | None:
        if fs.camera not in self.spec.cameras:
            raise DeviceError(self.spec.name, f"camera {fs.camera} is not in trigger group {self.spec.name}")
        members = self.pending.setdefault(fs.trigger_id, {})
        if fs.camera in members:
            self.duplicates += 1
            log.warning(
                "second frame set for one trigger ignored",
                group=self.spec.name,
                camera=fs.camera,
                trigger_id=fs.trigger_id,
            )
            return None
        members[fs.camera] = fs
        if len(members) == len(self.spec.cameras):
            del self.pending[fs.trigger_id]
            self.completed += 1
            out = GroupFrameSet(
                self.spec.name,
                fs.trigger_id,
                "hardware",
                {c: members[c] for c in self.spec.cameras},
                skew_of(members),
            )
            out.annotate(None)
            self._expire()
            return out
        self._expire()
        return None

    def _expire(self) -> None:
        while len(self.pending) > self.max_pending:
            trigger_id, members = self.pending.popitem(last=False)
            self.incomplete += 1
            log.warning(
                "incomplete trigger given up",
                group=self.spec.name,
                trigger_id=trigger_id,
                missing=sorted(set(self.spec.cameras) - set(members)),
            )
