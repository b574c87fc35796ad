"""A faithful fake of the OakLink seam: synthetic dai.ImgFrames (real depthai objects, with the camera
metadata a sensor writes) grouped by a real host-side Sync node built by the driver's own build_sync,
controls read from the real dai.CameraControl the driver sends, applied a few frames later and clamped
as the sensor does; faults: unplug (X_LINK_ERROR), silence, malformed groups, lost frames."""

from __future__ import annotations

import datetime
import time

import depthai as dai
import numpy as np

from agent.drivers.oak import OakDeviceInfo, OakLinkLost, build_sync


class FakeOakDevice:
    def __init__(self, device_id: str, width=160, height=90, control_latency_frames=2, fps=30.0):
        self.device_id = device_id
        self.width, self.height, self.fps = width, height, fps
        self.present = True
        self.exposure_us, self.iso, self.wb_k = 8000, 100, 5000
        self.auto_exposure = True
        self.control_latency_frames = control_latency_frames
        self.pending: list[list] = []
        self.seq = 0
        self.silent = False
        self.bad_groups = 0
        self.lose_frames = 0  # sequence numbers the device burns without delivering
        self.backlog = 0  # groups already queued before the grab (old timestamps)
        self.controls_received: list[dai.CameraControl] = []

    def apply(self, ctrl: dai.CameraControl) -> None:
        cmd = dai.CameraControl.Command
        if ctrl.getCommand(cmd.AE_MANUAL):
            frame_time_us = 1e6 / self.fps
            exposure = ctrl.getExposureTime().total_seconds() * 1e6
            self.exposure_us = int(min(exposure, frame_time_us, 33_000) // 10 * 10)  # 10 us line steps
            self.iso = int(min(max(ctrl.getSensitivity(), 100), 1600))
            self.auto_exposure = False
        if ctrl.getCommand(cmd.AE_AUTO):
            self.auto_exposure = True
            self.exposure_us = 12_000
        if ctrl.getCommand(cmd.AWB_MODE) and ctrl.awbMode == dai.CameraControl.AutoWhiteBalanceMode.OFF:
            self.wb_k = int(ctrl.wbColorTemp)
        elif ctrl.wbColorTemp:
            self.wb_k = int(ctrl.wbColorTemp)


class FakeOakBus:
    def __init__(self, *devices: FakeOakDevice):
        self.devices = {d.device_id: d for d in devices}
        self.opened: list[str] = []

    def link(self) -> FakeOakLink:
        return FakeOakLink(self)


def _stamp(delta: datetime.timedelta) -> dai.Timestamp:
    ts = dai.Timestamp()
    ns = int(delta.total_seconds() * 1e9)
    ts.sec, ts.nsec = ns // 1_000_000_000, ns % 1_000_000_000
    return ts


class FakeOakLink:
    def __init__(self, bus: FakeOakBus):
        self.bus = bus
        self.device: FakeOakDevice | None = None
        self.pipeline = None

    def open(self, device_id, options) -> OakDeviceInfo:
        candidates = [d for d in self.bus.devices.values() if d.present]
        if device_id is not None:
            candidates = [d for d in candidates if d.device_id == device_id]
        if not candidates:
            raise OakLinkLost(f"X_LINK_DEVICE_NOT_FOUND: no device {device_id or ''}")
        dev = self.device = candidates[0]
        self.bus.opened.append(dev.device_id)
        self.streams = options.stream_names()
        self.pipeline = dai.Pipeline(False)
        sync = build_sync(self.pipeline, self.streams, options.sync_threshold_ms, on_host=True)
        self.inputs = {s: sync.inputs[s].createInputQueue() for s in self.streams}
        self.out = sync.out.createOutputQueue(maxSize=8, blocking=False)
        self.pipeline.start()
        self.imu_seq = 0
        self.last_imu = dai.Clock.now()
        return OakDeviceInfo(
            device_id=dev.device_id,
            name="OAK-D-FAKE",
            intrinsics={
                "width": dev.width,
                "height": dev.height,
                "fx": 100.0,
                "fy": 100.0,
                "cx": dev.width / 2,
                "cy": dev.height / 2,
            },
            baseline_m=0.075,
            imu=options.imu,
        )

    def _alive(self) -> FakeOakDevice:
        dev = self.device
        if dev is None or not dev.present:
            raise OakLinkLost(
                "Communication exception - possible device error/misconfiguration. Original "
                "message 'Couldn't read data from stream: 'sync' (X_LINK_ERROR)'"
            )
        return dev

    def _frames(self, dev: FakeOakDevice, ts: datetime.timedelta, bad: bool) -> None:
        for pending in dev.pending:
            pending[0] -= 1
        for pending in [p for p in dev.pending if p[0] <= 0]:
            dev.apply(pending[1])
            dev.pending.remove(pending)
        dev.seq += 1 + dev.lose_frames
        dev.lose_frames = 0
        level = min(255, dev.exposure_us // 100)
        for name in self.streams:
            f = dai.ImgFrame()
            if name == "color":
                bgr = np.full((dev.height, dev.width, 3), level, np.uint8)
                bgr[0, 0] = (1, 2, 3)
                f.setCvFrame(bgr, dai.ImgFrame.Type.BGR888i)
                cam = f.cam
                cam.exposureTimeUs, cam.sensitivityIso, cam.wbColorTemp = dev.exposure_us, dev.iso, dev.wb_k
                cam.lensPosition = 130
                f.cam = cam
            elif name == "depth":
                h, w = (dev.height // 2, dev.width // 2) if bad else (dev.height, dev.width)
                depth = np.full((h, w), 800, np.uint16)
                depth[:, : w // 4] = 0  # no stereo match at the left edge, as on a real OAK
                f.setFrame(depth)
                f.setType(dai.ImgFrame.Type.RAW16)
                f.setWidth(w)
                f.setHeight(h)
            else:
                f.setCvFrame(np.full((dev.height, dev.width), 90, np.uint8), dai.ImgFrame.Type.GRAY8)
            f.setTimestamp(ts)
            f.setTimestampDevice(ts - datetime.timedelta(seconds=1000))  # the device's own boot clock
            f.setSequenceNum(dev.seq)
            self.inputs[name].send(f)

    def next_group(self, timeout_s: float):
        dev = self._alive()
        if dev.silent:
            time.sleep(timeout_s)
            return None
        if dev.backlog:
            dev.backlog -= 1
            ts = dai.Clock.now() - datetime.timedelta(milliseconds=500)
        else:
            time.sleep(0.002)
            ts = dai.Clock.now()
        bad = dev.bad_groups > 0
        dev.bad_groups -= bad
        self._frames(dev, ts, bad)
        group = self.out.get(datetime.timedelta(seconds=max(timeout_s, 0.05)))
        if group is None:
            return None
        return {name: msg for name, msg in group}

    def imu_packets(self):
        self._alive()
        now = dai.Clock.now()
        out = []
        for _ in range(3):
            self.imu_seq += 1
            p = dai.IMUPacket()
            a, g = dai.IMUReportAccelerometer(), dai.IMUReportGyroscope()
            a.x, a.y, a.z = 0.0, -9.81, 0.0
            g.x, g.y, g.z = 0.001, 0.0, -0.002
            a.timestamp = g.timestamp = _stamp(now)
            a.sequence = g.sequence = self.imu_seq
            p.acceleroMeter, p.gyroscope = a, g
            out.append(p)
        return out

    def send_control(self, control) -> None:
        dev = self._alive()
        dev.controls_received.append(control)
        dev.pending.append([dev.control_latency_frames, control])

    def close(self) -> None:
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline = None
