"""Faithful fakes of the device layers the camera drivers sit on (only the device, never the driver).

``FakeUvcBus`` plays the kernel: /dev/videoN nodes and /dev/v4l/by-id links in a temporary folder, and
``factory`` stands in for ``cv2.VideoCapture(path, cv2.CAP_V4L2)`` with V4L2 semantics as OpenCV exposes
them: raw control values with ranges (set() is False outside them), integer exposure steps of 100 us,
buffered frames stamped with CLOCK_MONOTONIC in CAP_PROP_POS_MSEC, reads that fail once unplugged.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np


class FakeUvcDevice:
    def __init__(
        self,
        serial: str,
        marker: int,
        width=640,
        height=480,
        fps=30.0,
        sizes=((640, 480), (1280, 720), (2560, 720)),
    ):
        self.serial = serial
        self.marker = marker  # written into pixel (0, 0) so a test can tell cameras apart
        self.sizes = set(sizes)
        self.props = {
            cv2.CAP_PROP_FRAME_WIDTH: float(width),
            cv2.CAP_PROP_FRAME_HEIGHT: float(height),
            cv2.CAP_PROP_FPS: float(fps),
            cv2.CAP_PROP_AUTO_EXPOSURE: 3.0,
            cv2.CAP_PROP_EXPOSURE: 156.0,
            cv2.CAP_PROP_GAIN: 0.0,
            cv2.CAP_PROP_AUTO_WB: 1.0,
            cv2.CAP_PROP_WB_TEMPERATURE: 4600.0,
            cv2.CAP_PROP_FOCUS: 0.0,
            cv2.CAP_PROP_AUTOFOCUS: 1.0,
            cv2.CAP_PROP_BUFFERSIZE: 4.0,
            cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter_fourcc(*"YUYV")),
        }
        self.ranges = {
            cv2.CAP_PROP_EXPOSURE: (1, 5000),
            cv2.CAP_PROP_GAIN: (0, 100),
            cv2.CAP_PROP_WB_TEMPERATURE: (2800, 6500),
            cv2.CAP_PROP_FOCUS: (0, 255),
            cv2.CAP_PROP_FPS: (5, 60),
        }
        self.integer_props = {cv2.CAP_PROP_EXPOSURE, cv2.CAP_PROP_GAIN, cv2.CAP_PROP_WB_TEMPERATURE}
        self.present = True
        self.hang_s = 0.0  # the next read blocks this long (a stalled USB transfer)
        self.bad_frames = 0  # the next N frames arrive truncated
        self.refuse: set[int] = set()  # controls the firmware refuses outright
        self.buffered: list[tuple[np.ndarray, float]] = []
        self.sequence = 0
        self.lock = threading.Lock()

    def image(self) -> np.ndarray:
        w, h = int(self.props[cv2.CAP_PROP_FRAME_WIDTH]), int(self.props[cv2.CAP_PROP_FRAME_HEIGHT])
        level = min(255, int(self.props[cv2.CAP_PROP_EXPOSURE]) // 2)  # brighter with longer exposure
        img = np.full((h, w, 3), level, np.uint8)
        img[0, 0] = self.marker
        img[0, 1] = self.sequence % 256
        img[0, w // 2] = (10, 20, 30)  # right half of a side-by-side frame starts here
        self.sequence += 1
        return img

    def fill_buffer(self, n: int, age_s: float = 0.5) -> None:
        """Frames the driver queued before now (as V4L2 keeps a ring of buffers)."""
        now_ms = time.monotonic() * 1000
        self.buffered = [(self.image(), now_ms - age_s * 1000 + i) for i in range(n)]


class FakeCapture:
    def __init__(self, device: FakeUvcDevice | None):
        self.device = device
        self.opened = device is not None and device.present
        self.pos_msec = 0.0

    def isOpened(self) -> bool:
        return self.opened

    def read(self):
        dev = self.device
        if not self.opened or not dev.present:
            return False, None
        if dev.hang_s:
            hang, dev.hang_s = dev.hang_s, 0.0
            time.sleep(hang)
        with dev.lock:
            if dev.buffered:
                image, self.pos_msec = dev.buffered.pop(0)
                return True, image
            time.sleep(0.002)
            image = dev.image()
            self.pos_msec = time.monotonic() * 1000
            if dev.bad_frames:
                dev.bad_frames -= 1
                return True, image[: image.shape[0] // 2]
            return True, image

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.pos_msec
        return self.device.props.get(prop, -1.0) if self.opened else 0.0

    def set(self, prop: int, value: float) -> bool:
        dev = self.device
        if not self.opened or not dev.present or prop in dev.refuse or prop not in dev.props:
            return False
        lo, hi = dev.ranges.get(prop, (-1e12, 1e12))
        if not lo <= value <= hi:
            return False  # V4L2 answers ERANGE and OpenCV's set() returns False
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            w = value if prop == cv2.CAP_PROP_FRAME_WIDTH else dev.props[cv2.CAP_PROP_FRAME_WIDTH]
            h = value if prop == cv2.CAP_PROP_FRAME_HEIGHT else dev.props[cv2.CAP_PROP_FRAME_HEIGHT]
            # like V4L2 S_FMT the driver picks the nearest size it has; the call still "succeeds"
            if (int(w), int(h)) not in dev.sizes and prop == cv2.CAP_PROP_FRAME_HEIGHT:
                w, h = min(dev.sizes, key=lambda s: abs(s[0] - w) + abs(s[1] - h))
            dev.props[cv2.CAP_PROP_FRAME_WIDTH], dev.props[cv2.CAP_PROP_FRAME_HEIGHT] = float(w), float(h)
            dev.buffered.clear()
            return True
        dev.props[prop] = float(int(value)) if prop in dev.integer_props else float(value)
        return True

    def release(self) -> None:
        self.opened = False


class FakeUvcBus:
    """/dev/videoN nodes and by-id links in a folder; plug, unplug and replug at another index."""

    def __init__(self, root: Path):
        self.dev = root / "dev"
        self.by_id = root / "dev" / "v4l" / "by-id"
        self.by_id.mkdir(parents=True)
        self.nodes: dict[str, FakeUvcDevice] = {}
        self.opens: list[str] = []

    def link_name(self, device: FakeUvcDevice) -> str:
        return f"usb-Fake_Cam_{device.serial}-video-index0"

    def plug(self, device: FakeUvcDevice, index: int) -> str:
        node = self.dev / f"video{index}"
        node.touch()
        link = self.by_id / self.link_name(device)
        if link.is_symlink():
            link.unlink()
        os.symlink(os.path.relpath(node, self.by_id), link)
        self.nodes[os.path.realpath(node)] = device
        device.present = True
        return str(node)

    def unplug(self, device: FakeUvcDevice) -> None:
        device.present = False
        (self.by_id / self.link_name(device)).unlink(missing_ok=True)
        for path, dev in list(self.nodes.items()):
            if dev is device:
                Path(path).unlink()
                del self.nodes[path]

    def factory(self, target, api):
        assert api == cv2.CAP_V4L2, "live cameras must be opened through V4L2"
        path = os.path.realpath(str(target))
        self.opens.append(path)
        return FakeCapture(self.nodes.get(path))
