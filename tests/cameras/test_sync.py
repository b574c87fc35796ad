"""Trigger groups: strobe timing limits, assembly by trigger id, pairing by timestamp."""

from __future__ import annotations

import time

import numpy as np
import pytest

from agent.capture.sync import (
    StrobeLimits,
    TimestampPairer,
    TriggerAssembler,
    TriggerGroup,
    TriggerGroupSpec,
    fire_group,
    strobe_timing,
)
from agent.drivers.base import Frame, FrameSet, Trigger
from agent.drivers.sim.camera import SimCamera, SimCameraOptions
from agent.drivers.sim.strobe import SimStrobe, SimStrobeOptions
from agent.errors import DeviceTimeout, LimitError, ProtocolError

MS = 1_000_000


def fs(camera: str, t_ms: float, trigger_id: str = "t") -> FrameSet:
    img = np.zeros((2, 2), np.uint8)
    return FrameSet(
        camera=camera,
        trigger_id=trigger_id,
        frames={"color": Frame("color", img, int(t_ms * MS), 0)},
        settings={},
    )


def test_pulse_covers_every_exposure_with_margin():
    t = strobe_timing({"a": 300.0}, jitter_us=20)
    assert (t.delay_us, t.pulse_us) == (0.0, 320.0)
    t = strobe_timing({"l": 300.0, "r": 300.0}, {"l": 50.0, "r": 80.0}, jitter_us=20, rate_hz=14)
    assert t.delay_us == 30.0 and t.pulse_us == 370.0  # from 20 us before l opens to 20 us after r closes
    start, end = t.exposure_window_us
    assert t.delay_us <= start and t.delay_us + t.pulse_us >= end
    assert t.duty == pytest.approx(370e-6 * 14)


def test_combinations_the_strobe_cannot_deliver_are_refused():
    limits = StrobeLimits(name="leds", max_pulse_us=5000, max_duty=0.10)
    with pytest.raises(LimitError, match="at most 5000"):
        strobe_timing({"a": 8000.0}, limits=limits)
    with pytest.raises(LimitError, match="duty"):
        strobe_timing({"a": 4000.0}, rate_hz=30, limits=limits)  # 12 % duty
    with pytest.raises(LimitError, match="period"):
        strobe_timing({"a": 4000.0}, rate_hz=250, limits=StrobeLimits(max_duty=1.0))
    with pytest.raises(LimitError, match="manual exposure"):
        strobe_timing({"a": None})
    group = TriggerGroup(TriggerGroupSpec(cameras=["l", "r"], mode="hardware"))
    with pytest.raises(LimitError, match="no exposure"):
        group.strobe_timing({"l": 300.0})


def test_limits_are_read_from_the_strobe_device():
    strobe = SimStrobe("s", SimStrobeOptions(max_pulse_us=400, max_duty=0.2))
    limits = StrobeLimits.of(strobe)
    assert limits.max_pulse_us == 400 and limits.max_duty == 0.2 and limits.name == "s"
    with pytest.raises(LimitError):
        strobe_timing({"a": 500.0}, limits=limits)


def test_hardware_group_joins_by_trigger_id_only():
    group = TriggerGroup(TriggerGroupSpec(name="pair", cameras=["l", "r"], mode="hardware"))
    trig = Trigger("run:3", 0)
    out = group.assemble([fs("l", 0.0, "run:3"), fs("r", 40.0, "run:3")], trig)  # skew is only recorded
    assert out.skew_ns == 40 * MS and out.framesets["l"].extra["sync"]["mode"] == "hardware"
    with pytest.raises(ProtocolError, match="other ids"):
        group.assemble([fs("l", 0.0, "run:3"), fs("r", 0.0, "run:2")], trig)


def test_software_group_pairs_within_tolerance_and_records_skew():
    group = TriggerGroup(TriggerGroupSpec(name="pair", cameras=["l", "r"], tolerance_ms=5))
    trig = Trigger("run:1", 0)
    out = group.assemble([fs("l", 100.0), fs("r", 103.5)], trig)
    assert out.skew_ns == int(3.5 * MS)
    assert out.framesets["r"].extra["sync"] == {
        "group": "pair",
        "mode": "software",
        "skew_ns": int(3.5 * MS),
        "tolerance_ns": 5 * MS,
        "members": ["l", "r"],
    }
    with pytest.raises(DeviceTimeout, match="apart"):
        group.assemble([fs("l", 100.0), fs("r", 106.0)], trig)
    assert group.health()["rejected"] == 1 and group.health()["max_skew_ms"] == pytest.approx(3.5)


def test_timestamp_pairer_drops_frames_without_partner():
    pairer = TimestampPairer(TriggerGroupSpec(name="g", cameras=["a", "b"], tolerance_ms=5))
    a_times = [0, 33, 66, 100]
    b_times = [2, 35, 101]  # b lost its frame near 66
    out = []
    for ta, tb in zip(a_times, b_times + [None], strict=True):
        for cam, t in (("a", ta), ("b", tb)):
            if t is not None:
                got = pairer.add(fs(cam, t))
                if got:
                    out.append(got)
    pairs = [
        (
            round(g.framesets["a"].frames["color"].capture_ns / MS),
            round(g.framesets["b"].frames["color"].capture_ns / MS),
        )
        for g in out
    ]
    assert pairs == [(0, 2), (33, 35), (100, 101)]
    assert pairer.stats.unmatched_dropped == {"a": 1, "b": 0}
    assert pairer.stats.max_skew_ns == 2 * MS


def test_trigger_assembler_never_mixes_pulses():
    asm = TriggerAssembler(TriggerGroupSpec(name="g", cameras=["l", "r"], mode="hardware"), max_pending=2)
    assert asm.add(fs("l", 0, "1")) is None
    assert asm.add(fs("l", 10, "2")) is None  # r missed pulse 1
    got = asm.add(fs("r", 11, "2"))
    assert got.trigger_id == "2" and set(got.framesets) == {"l", "r"}
    for i in (3, 4, 5):
        asm.add(fs("l", i * 10, str(i)))
    assert asm.incomplete >= 1 and "1" not in asm.pending  # pulse 1 given up, never paired with a later r
    assert asm.add(fs("l", 50, "5")) is None and asm.duplicates == 1


def test_fire_group_strobes_once_and_every_camera_shares_the_trigger():
    cams = {
        n: SimCamera(n, SimCameraOptions(scene="stems", width=64, height=48, exposure_us=300))
        for n in ("l", "r")
    }
    for c in cams.values():
        c.open()
    strobe = SimStrobe("s", SimStrobeOptions())
    strobe.open()
    group = TriggerGroup(TriggerGroupSpec(name="pair", cameras=["l", "r"], mode="hardware", strobe="s"))
    timing = group.strobe_timing(
        {n: c.settings().exposure_us for n, c in cams.items()}, rate_hz=12, limits=StrobeLimits.of(strobe)
    )
    trig = Trigger("run:0", time.time_ns())
    out = fire_group(group, cams, trig, timeout=10, strobe=strobe, timing=timing)
    assert set(out.framesets) == {"l", "r"}
    assert all(f.trigger_id == "run:0" for f in out.framesets.values())
    assert len(strobe.pulses) == 1 and strobe.pulses[0][1] == pytest.approx(320.0)


def test_timestamp_pairer_forgets_frames_of_a_previous_connection():
    pairer = TimestampPairer(TriggerGroupSpec(name="g", cameras=["a", "b"], tolerance_ms=5))
    old = fs("a", 100.0)
    old.extra["connection_epoch"] = 1
    assert pairer.add(old) is None
    new = fs("a", 400.0)
    new.extra["connection_epoch"] = 2  # camera a vanished and was reopened
    assert pairer.add(new) is None
    got = pairer.add(fs("b", 101.0))  # would have matched the old frame
    assert got is None and pairer.stats.unmatched_dropped["a"] == 1
    got = pairer.add(fs("b", 401.0))
    assert got.framesets["a"] is new
