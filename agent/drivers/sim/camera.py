"""Simulated cameras: render the simulated scene from the current pose of the simulated stage.

The image changes with the turntable angle exactly as a real object would (the texture is fixed to the
object's surface), so structure-from-motion on these frames works; every frame set carries the scene's
ground truth, the intrinsics and the camera pose.
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CameraSettings, Frame, FrameSet, SafeStateMixin, Trigger
from agent.errors import DeviceError, DeviceRejected, DeviceTimeout

REFERENCE_EXPOSURE_US = 10_000.0  # the exposure at which the scene renders at its nominal brightness


class SimCameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scene: str = "tuber"
    seed: int = Field(default=0, ge=0)
    stage: str | None = Field(default=None, description="turntable or gantry whose pose moves the view")
    width: int | None = Field(default=None, ge=16, le=8192)
    height: int | None = Field(default=None, ge=16, le=8192)
    fx: float | None = Field(default=None, gt=0)
    exposure_us: float = Field(default=REFERENCE_EXPOSURE_US, gt=0, le=1_000_000)
    gain: float = Field(default=1.0, ge=1.0, le=16.0)
    white_balance_k: float = Field(default=5500.0, ge=2000, le=10000)
    noise_sigma: float = Field(default=1.5, ge=0, le=50, description="image noise, grey levels")
    hardware_id: str | None = None
    fail_every: int | None = Field(default=None, ge=1, description="fault injection: every Nth grab times out")

    def device_refs(self) -> dict[str, str | None]:
        return {"stage": self.stage}


class SimCamera(SafeStateMixin):
    """A colour camera looking at the simulated scene."""

    role = "camera"
    Options = SimCameraOptions
    streams: tuple[str, ...] = ("color",)

    def __init__(self, name: str, options: SimCameraOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self.ctx = ctx
        self.hardware_id = options.hardware_id or f"sim:{name}:{options.scene}:{options.seed}"
        self._scene = None
        self._camera = None
        self._world_to_cam = None
        self._settings = CameraSettings(exposure_us=options.exposure_us, gain=options.gain,
                                        white_balance_k=options.white_balance_k, auto_exposure=False,
                                        auto_white_balance=False, trigger_mode="software")
        self._sequence = itertools.count()
        self._grabs = 0
        self.dropped = 0
        self._lock = threading.Lock()
        self._open = False

    # lifecycle ---------------------------------------------------------------------------------
    def open(self) -> None:
        from agent.drivers.sim.scene import PinholeCamera, default_camera_for, make_scene

        self._scene = make_scene(self.options.scene, seed=self.options.seed)
        camera, world_to_cam = default_camera_for(self.options.scene)
        if self.options.width or self.options.height or self.options.fx:
            w = self.options.width or camera.width
            h = self.options.height or camera.height
            fx = self.options.fx or camera.fx * w / camera.width
            camera = PinholeCamera.from_fov(w, h, fx)
        self._camera = camera
        self._world_to_cam = np.asarray(world_to_cam, dtype=np.float64)
        self._settings.width, self._settings.height = camera.width, camera.height
        self._open = True

    def close(self) -> None:
        self._open = False

    def probe(self) -> dict[str, Any]:
        return {"device": self.name, "kind": "sim.camera", "hardware_id": self.hardware_id,
                "state": "open" if self._open else "closed", "scene": self.options.scene,
                "resolution": [self._settings.width, self._settings.height]}

    def health(self) -> dict[str, Any]:
        return {"ok": self._open, "grabs": self._grabs, "dropped": self.dropped}

    # settings ----------------------------------------------------------------------------------
    def settings(self) -> CameraSettings:
        return CameraSettings(**self._settings.__dict__)

    def configure(self, settings: CameraSettings) -> CameraSettings:
        if settings.width is not None or settings.height is not None:
            if (settings.width, settings.height) != (self._settings.width, self._settings.height):
                raise DeviceRejected(self.name, "the simulated camera's resolution is fixed by its config")
        if settings.exposure_us is not None and not 1 <= settings.exposure_us <= 1_000_000:
            raise DeviceRejected(self.name, f"exposure {settings.exposure_us} us outside 1..1000000 us")
        if settings.gain is not None and not 1.0 <= settings.gain <= 16.0:
            raise DeviceRejected(self.name, f"gain {settings.gain} outside 1..16")
        with self._lock:  # takes effect from the next grab
            self._settings = self._settings.merged(settings)
        return self.settings()

    # capture -----------------------------------------------------------------------------------
    def _stage_pose(self) -> dict[str, Any]:
        if self.options.stage is None or self.ctx is None:
            return {}
        return self.ctx.device(self.options.stage, asker=self.name).pose()

    def _brightness(self, settings: CameraSettings) -> float:
        return (settings.exposure_us or REFERENCE_EXPOSURE_US) / REFERENCE_EXPOSURE_US * (settings.gain or 1.0)

    def _view(self, pose: dict[str, Any]) -> np.ndarray:
        """World-to-camera for the current stage pose (a gantry carries the camera by x/y/z mm)."""
        w2c = self._world_to_cam.copy()
        if "x_mm" in pose:
            offset = np.array([pose["x_mm"], pose["y_mm"], pose["z_mm"]]) / 1000.0
            w2c[:3, 3] -= w2c[:3, :3] @ offset
        return w2c

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        if not self._open:
            raise DeviceError(self.name, "camera is not open")
        self._grabs += 1
        if self.options.fail_every and self._grabs % self.options.fail_every == 0:
            self.dropped += 1
            raise DeviceTimeout(self.name, f"no frame within {timeout:.2f} s (injected fault)")
        with self._lock:
            settings = self.settings()
        pose = self._stage_pose()
        angle = float(pose.get("turntable_deg", 0.0))
        w2c = self._view(pose)
        t0 = time.monotonic()
        render = self._scene.render(self._camera, w2c, turntable_deg=angle, outputs=("color",),
                                    noise_seed=(self.options.seed * 1_000_003 + self._grabs) % 2**31,
                                    exposure_gain=self._brightness(settings))
        if time.monotonic() - t0 > timeout:
            self.dropped += 1
            raise DeviceTimeout(self.name, f"render took longer than the {timeout:.2f} s grab timeout")
        frame = Frame(stream="color", image=render.color, capture_ns=time.time_ns(),
                      sequence=next(self._sequence))
        return FrameSet(camera=self.name, trigger_id=trigger.trigger_id, frames={"color": frame},
                        settings=settings.to_dict(), intrinsics=self._intrinsics(),
                        ground_truth=self._scene.ground_truth(turntable_deg=angle),
                        extra={"camera_pose": {"world_to_cam": w2c.tolist()}, "hardware_id": self.hardware_id})

    def _intrinsics(self) -> dict[str, Any]:
        return self._camera.to_dict()
