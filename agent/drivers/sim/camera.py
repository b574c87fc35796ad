"""Simulated cameras: render the simulated scene from the current pose of the simulated stage.

The image changes with the turntable angle exactly as a real object would (the texture is fixed to the
object's surface), so structure-from-motion on these frames works; every frame set carries the scene's
ground truth, the intrinsics and the camera pose.
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agent import codec
from agent.drivers.base import CameraSettings, Frame, FrameSet, Role, SafeStateMixin, Trigger
from agent.errors import DeviceDisconnected, DeviceError, DeviceRejected, DeviceTimeout

REFERENCE_EXPOSURE_US = 10_000.0  # the exposure at which the scene renders at its nominal brightness
MOVING_SCENES = ("conveyor", "greenhouse")  # sim.rgbd only: scenes that move with time, in their own modules


class SimCameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scene: str = "tuber"
    seed: int = Field(default=0, ge=0, le=2**32 - 1)
    stage: str | None = Field(default=None, description="turntable or gantry whose pose moves the view")
    width: int | None = Field(default=None, ge=16, le=8192)
    height: int | None = Field(default=None, ge=16, le=8192)
    fx: float | None = Field(default=None, gt=0, le=100_000)
    exposure_us: float = Field(default=REFERENCE_EXPOSURE_US, gt=0, le=1_000_000)
    gain: float = Field(default=1.0, ge=1.0, le=16.0)
    white_balance_k: float = Field(default=5500.0, ge=2000, le=10000)
    noise_sigma: float = Field(default=1.5, ge=0, le=50, description="image noise, grey levels")
    hardware_id: str | None = None
    fail_every: int | None = Field(
        default=None, ge=1, description="fault injection: every Nth grab times out"
    )
    vanish_at: list[int] = Field(
        default_factory=list,
        description="fault injection: these grab numbers find the camera unplugged; "
        "the next grab reopens it (a new connection epoch)",
    )

    def device_refs(self) -> dict[str, str | None]:
        return {"stage": self.stage}


class SimCamera(SafeStateMixin):
    """A colour camera looking at the simulated scene."""

    role = Role.CAMERA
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
        self._settings = CameraSettings(
            exposure_us=options.exposure_us,
            gain=options.gain,
            white_balance_k=options.white_balance_k,
            auto_exposure=False,
            auto_white_balance=False,
            trigger_mode="software",
        )
        self._sequence = itertools.count()
        self._grabs = 0
        self.dropped = 0
        self.epoch = 1
        self.reconnects = 0
        self._vanished = False
        self._lock = threading.Lock()
        self._open = False

    # lifecycle ---------------------------------------------------------------------------------
    def open(self) -> None:
        from agent.drivers.sim.scene import PinholeCamera, default_camera_for, make_scene

        if self.options.scene == "conveyor":  # the belt moves with time: its own module (sim/conveyor.py)
            from agent.drivers.sim.conveyor import open_conveyor

            self._scene, camera, world_to_cam = open_conveyor(self.options)
        elif self.options.scene == "greenhouse":  # the UGV loops round a row: sim/greenhouse.py
            from agent.drivers.sim.greenhouse import open_greenhouse

            self._scene, camera, world_to_cam = open_greenhouse(self.options)
        else:
            self._scene = make_scene(self.options.scene, seed=self.options.seed)
            camera, world_to_cam = default_camera_for(self.options.scene)
        if self.options.scene not in ("conveyor", "greenhouse") and (
            self.options.width or self.options.height or self.options.fx
        ):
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
        return {
            "device": self.name,
            "kind": "sim.camera",
            "hardware_id": self.hardware_id,
            "state": "open" if self._open else "closed",
            "scene": self.options.scene,
            "resolution": [self._settings.width, self._settings.height],
        }

    def health(self) -> dict[str, Any]:
        return {
            "ok": self._open and not self._vanished,
            "connected": not self._vanished,
            "grabs": self._grabs,
            "dropped": self.dropped,
            "reconnects": self.reconnects,
            "epoch": self.epoch,
        }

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
    def _inject_faults(self, timeout: float) -> None:
        """Configured faults, in the order a real camera shows them: gone, then reopened, or late."""
        self._grabs += 1
        if self._vanished:  # reopened by its hardware id before this grab, as the real drivers do
            self._vanished = False
            self.epoch += 1
            self.reconnects += 1
        if self._grabs in self.options.vanish_at:
            self._vanished = True
            raise DeviceDisconnected(self.name, f"camera {self.hardware_id} vanished (injected fault)")
        if self.options.fail_every and self._grabs % self.options.fail_every == 0:
            self.dropped += 1
            raise DeviceTimeout(self.name, f"no frame within {timeout:.2f} s (injected fault)")

    def _stage_pose(self) -> dict[str, Any]:
        if self.options.stage is None or self.ctx is None:
            return {}
        return self.ctx.device(self.options.stage, asker=self.name).pose()

    def _brightness(self, settings: CameraSettings) -> float:
        return (
            (settings.exposure_us or REFERENCE_EXPOSURE_US) / REFERENCE_EXPOSURE_US * (settings.gain or 1.0)
        )

    def _view(self, pose: dict[str, Any]) -> np.ndarray:
        """World-to-camera for the current stage pose (a gantry carries the camera by x/y/z mm)."""
        if hasattr(self._scene, "current_world_to_cam"):  # the scene moves the camera (a vehicle)
            return self._scene.current_world_to_cam()
        w2c = self._world_to_cam.copy()
        if "x_mm" in pose:
            offset = np.array([pose["x_mm"], pose["y_mm"], pose["z_mm"]]) / 1000.0
            w2c[:3, 3] -= w2c[:3, :3] @ offset
        return w2c

    def _require_open(self, timeout: float) -> None:
        if not self._open:
            raise DeviceError(self.name, "camera is not open")
        self._inject_faults(timeout)

    def _snapshot(self) -> tuple[CameraSettings, dict[str, Any], float, np.ndarray]:
        """Settings in effect, stage pose, turntable angle and view of this grab: read once, together."""
        with self._lock:
            settings = self.settings()
        pose = self._stage_pose()
        return settings, pose, float(pose.get("turntable_deg", 0.0)), self._view(pose)

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        self._require_open(timeout)
        settings, pose, angle, w2c = self._snapshot()
        t0 = time.monotonic()
        render = self._scene.render(
            self._camera,
            w2c,
            turntable_deg=angle,
            outputs=("color",),
            noise_seed=(self.options.seed * 1_000_003 + self._grabs) % 2**31,
            exposure_gain=self._brightness(settings),
        )
        if time.monotonic() - t0 > timeout:
            self.dropped += 1
            raise DeviceTimeout(self.name, f"render took longer than the {timeout:.2f} s grab timeout")
        frame = Frame(
            stream="color", image=render.color, capture_ns=time.time_ns(), sequence=next(self._sequence)
        )
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames={"color": frame},
            settings=settings.to_dict(),
            intrinsics=self._intrinsics(),
            ground_truth=self._scene.ground_truth(turntable_deg=angle),
            extra={
                "camera_pose": {"world_to_cam": w2c.tolist()},
                "hardware_id": self.hardware_id,
                "connection_epoch": self.epoch,
            },
        )

    def _intrinsics(self) -> dict[str, Any]:
        return self._camera.to_dict()


# --------------------------------------------------------------------------------------------------
# stereo pair and RGB-D camera


def _shifted_view(world_to_cam: np.ndarray, dx_m: float) -> np.ndarray:
    """The same orientation with the camera centre moved ``dx_m`` along its own x axis (rectified pair)."""
    shift = np.eye(4)
    shift[0, 3] = -dx_m
    return shift @ world_to_cam


class NoisePool:
    """Fresh-looking sensor noise at video rate: one large pre-drawn pool, a random window per frame.

    Drawing 2.7 M Gaussian samples per 1280x720 colour frame costs ~30 ms; a window at a random offset
    of a pool costs nothing, and neighbouring frames still get different noise. The noise is kept as
    its positive and negative parts in the image's own dtype, so adding it is two saturating passes."""

    SPARE = 1 << 17

    def __init__(self, shape: tuple[int, ...], sigma: float, seed: int, dtype=np.uint8):
        self.shape = shape
        self.size = int(np.prod(shape))
        self._rng = np.random.default_rng(seed)
        noise = np.round(self._rng.standard_normal(self.size + self.SPARE) * sigma)
        self.positive = np.clip(noise, 0, None).astype(dtype)
        self.negative = np.clip(-noise, 0, None).astype(dtype)

    def apply(self, image: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """``image`` + noise, saturated; where ``mask`` is 0 the result is 0."""
        offset = int(self._rng.integers(0, self.SPARE))
        pos = self.positive[offset : offset + self.size].reshape(self.shape)
        neg = self.negative[offset : offset + self.size].reshape(self.shape)
        out = codec.grab_buffer(image.shape, image.dtype)  # zeroed; the bus sends it without a copy
        cv2.add(image, pos, dst=out, mask=mask)
        cv2.subtract(out, neg, dst=out, mask=mask)
        return out


class SimStereoOptions(SimCameraOptions):
    model_config = ConfigDict(extra="forbid")
    width: int | None = Field(default=1280, ge=16, le=8192)
    height: int | None = Field(default=720, ge=16, le=8192)
    baseline_mm: float = Field(default=60.0, gt=0, le=2000)
    depth_stream: bool = Field(default=False, description="also publish the true left-view depth (uint16 mm)")


class SimStereoCamera(SimCamera):
    """A rectified stereo pair: identical intrinsics, the right camera ``baseline_mm`` along +x."""

    Options = SimStereoOptions

    def __init__(self, name: str, options: SimStereoOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.streams = ("left", "right", "depth") if options.depth_stream else ("left", "right")
        self.hardware_id = options.hardware_id or f"sim:{name}:stereo:{options.scene}:{options.seed}"

    def probe(self) -> dict[str, Any]:
        return {**super().probe(), "kind": "sim.stereo", "baseline_mm": self.options.baseline_mm}

    def stereo_calibration(self) -> dict[str, Any]:
        cam = self._camera
        b = self.options.baseline_mm / 1000.0
        return {
            "K": cam.K.tolist(),
            "width": cam.width,
            "height": cam.height,
            "baseline_m": b,
            "rectified": True,
            "R": np.eye(3).tolist(),
            "T_m": [-b, 0.0, 0.0],
            # disparity d (px) of a point at depth Z (m): d = fx * b / Z
            "fx_times_baseline": cam.fx * b,
        }

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        self._require_open(timeout)
        settings, pose, angle, left_w2c = self._snapshot()
        right_w2c = _shifted_view(left_w2c, self.options.baseline_mm / 1000.0)
        t0 = time.monotonic()
        seed = (self.options.seed * 1_000_003 + self._grabs * 2) % 2**31
        gain = self._brightness(settings)
        outputs = ("color", "depth") if self.options.depth_stream else ("color",)
        left = self._scene.render(
            self._camera,
            left_w2c,
            turntable_deg=angle,
            outputs=outputs,
            noise_seed=seed,
            exposure_gain=gain,
            noise_std=self.options.noise_sigma,
        )
        right = self._scene.render(
            self._camera,
            right_w2c,
            turntable_deg=angle,
            outputs=("color",),
            noise_seed=seed + 1,
            exposure_gain=gain,
            noise_std=self.options.noise_sigma,
        )
        if time.monotonic() - t0 > timeout:
            self.dropped += 1
            raise DeviceTimeout(self.name, f"render took longer than the {timeout:.2f} s grab timeout")
        capture_ns = time.time_ns()  # one trigger exposes both sensors at the same instant
        seq = next(self._sequence)
        frames = {
            "left": Frame("left", left.color, capture_ns, seq),
            "right": Frame("right", right.color, capture_ns, seq),
        }
        if self.options.depth_stream:
            frames["depth"] = Frame("depth", depth_to_mm(left.depth), capture_ns, seq)
        calib = self.stereo_calibration()
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames=frames,
            settings=settings.to_dict(),
            intrinsics={**self._intrinsics(), "stereo": calib},
            ground_truth=self._scene.ground_truth(turntable_deg=angle),
            extra={
                "camera_pose": {"world_to_cam": left_w2c.tolist(), "right_world_to_cam": right_w2c.tolist()},
                "stereo": calib,
                "hardware_id": self.hardware_id,
                "connection_epoch": self.epoch,
            },
        )


def depth_to_mm(depth_m: np.ndarray, min_m: float = 0.0, max_m: float = 65.0) -> np.ndarray:
    """Metric depth (0 = no surface) to uint16 millimetres, 0 outside the sensor's range."""
    mm = np.rint(depth_m * 1000.0)
    valid = (depth_m > min_m) & (depth_m <= max_m)
    return np.where(valid, mm, 0).astype(np.uint16)


class SimRGBDOptions(SimCameraOptions):
    model_config = ConfigDict(extra="forbid")
    width: int | None = Field(default=1280, ge=16, le=8192)
    height: int | None = Field(default=720, ge=16, le=8192)
    fps: float = Field(default=30.0, gt=0, le=120)
    exposure_us: float = Field(default=5000.0, gt=0, le=1_000_000)
    trigger_mode: Literal["free_run", "software"] = Field(
        default="free_run", description="free_run: frames come at fps and a slow reader loses some"
    )
    min_depth_m: float = Field(default=0.07, ge=0, le=100)
    max_depth_m: float = Field(default=3.0, gt=0, le=100)
    depth_noise_mm: float = Field(default=1.0, ge=0, le=100)
    imu: bool = Field(default=False, description="attach accelerometer/gyro samples (UGV rigs)")
    imu_rate_hz: float = Field(default=200.0, gt=0, le=2000)
    belt_speed_mps: float = Field(default=0.8, gt=0, le=3.0, description="scene 'conveyor': belt speed")
    belt_tubers: int = Field(default=50, ge=1, le=2000, description="scene 'conveyor': tubers on the belt")


class SimRGBDCamera(SimCamera):
    """Colour + depth (uint16 mm) from one viewpoint, pixel-aligned, like a D405/OAK-D aligned to colour.

    The clean render is cached by the scene while the rig pose is unchanged (a camera over a belt or on a
    parked vehicle); every frame still gets fresh sensor noise. In ``free_run`` the sensor ticks at
    ``fps`` from ``open()``: a grab returns the newest completed frame, frames nobody fetched in time are
    counted as dropped and show as gaps in the sequence numbers, as with a real free-running camera."""

    Options = SimRGBDOptions
    streams = ("color", "depth")

    def __init__(self, name: str, options: SimRGBDOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.hardware_id = options.hardware_id or f"sim:{name}:rgbd:{options.scene}:{options.seed}"
        self._settings.fps = options.fps
        self._settings.trigger_mode = options.trigger_mode
        self._t0_ns = 0
        self._last_tick = -1
        self._color_noise: NoisePool | None = None
        self._depth_noise: NoisePool | None = None

    def open(self) -> None:
        super().open()
        shape = (self._camera.height, self._camera.width)
        self._color_noise = NoisePool(shape + (3,), self.options.noise_sigma, self.options.seed * 7 + 1)
        depth_sigma = (
            0.0 if self.options.scene in ("conveyor", "greenhouse") else self.options.depth_noise_mm
        )  # own D405 / D435i models
        self._depth_noise = NoisePool(shape, depth_sigma, self.options.seed * 7 + 2, np.uint16)
        self._warm_up()
        self._t0_ns = time.monotonic_ns()
        self._last_tick = -1

    def _warm_up(self) -> None:
        """Render the opening view now, so the stream does not start with a long first frame."""
        try:
            pose = self._stage_pose()
        except DeviceError:
            return  # the stage is not ready yet; the first grab renders instead
        self._scene.render(
            self._camera,
            self._view(pose),
            turntable_deg=float(pose.get("turntable_deg", 0.0)),
            outputs=("color", "depth"),
            exposure_gain=self._brightness(self._settings),
        )

    def probe(self) -> dict[str, Any]:
        return {**super().probe(), "kind": "sim.rgbd", "fps": self.options.fps}

    def configure(self, settings: CameraSettings) -> CameraSettings:
        if settings.fps is not None and abs(settings.fps - (self._settings.fps or 0)) > 1e-6:
            raise DeviceRejected(self.name, "the simulated RGB-D camera's frame rate is fixed by its config")
        if settings.trigger_mode not in (None, "free_run", "software"):
            raise DeviceRejected(self.name, f"trigger mode {settings.trigger_mode!r} not supported")
        return super().configure(settings)

    def _wait_for_frame(self, trigger: Trigger, timeout: float) -> tuple[int, int]:
        """(sequence, capture monotonic ns) of the frame this grab returns, sleeping until it exists."""
        period_ns = int(1e9 / self.options.fps)
        if self._settings.trigger_mode == "software":
            return next(self._sequence), time.monotonic_ns()
        now = time.monotonic_ns()
        tick = (now - self._t0_ns) // period_ns
        if tick <= self._last_tick:  # the newest frame was already delivered: wait for the next one
            tick = self._last_tick + 1
            wake = self._t0_ns + tick * period_ns
            if (wake - now) / 1e9 > timeout:
                self.dropped += 1
                raise DeviceTimeout(self.name, f"no frame within {timeout:.2f} s")
            time.sleep((wake - now) / 1e9)
        if self._last_tick >= 0 and tick > self._last_tick + 1:
            self.dropped += tick - self._last_tick - 1  # frames the sensor made that nobody fetched
        self._last_tick = tick
        return int(tick), self._t0_ns + tick * period_ns

    def _brightness(self, settings: CameraSettings) -> float:
        # depth cameras run short exposures under their own lighting: nominal brightness at 5 ms
        return (settings.exposure_us or 5000.0) / 5000.0 * (settings.gain or 1.0)

    def _imu_samples(self, w2c: np.ndarray, t_from_ns: int, t_to_ns: int) -> list[dict[str, Any]]:
        # a parked rig: the accelerometer feels +g along world up, the gyro reads noise around zero
        rng = np.random.default_rng(t_to_ns % 2**32)
        up_cam = w2c[:3, :3] @ np.array([0.0, 0.0, 9.80665])
        step = int(1e9 / self.options.imu_rate_hz)
        out = []
        for t in range(t_from_ns + step, t_to_ns + 1, step):
            out.append(
                {
                    "t_ns": t - time.monotonic_ns() + time.time_ns(),
                    "accel_mps2": (up_cam + rng.normal(0, 0.02, 3)).round(5).tolist(),
                    "gyro_rps": rng.normal(0, 0.001, 3).round(6).tolist(),
                }
            )
        return out

    def _scene_imu(self, t_from_ns: int, t_to_ns: int) -> list[dict[str, Any]]:
        """The scene's IMU samples between two sensor ticks, stamped on the host clock like the frames."""
        to_wall = time.time_ns() - time.monotonic_ns()
        samples = self._scene.imu_between((t_from_ns - self._t0_ns) / 1e9, (t_to_ns - self._t0_ns) / 1e9)
        return [{"t_ns": self._t0_ns + int(s.pop("t_s") * 1e9) + to_wall, **s} for s in samples]

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        self._require_open(timeout)
        previous_tick_ns = self._t0_ns + max(self._last_tick, 0) * int(1e9 / self.options.fps)
        seq, capture_mono_ns = self._wait_for_frame(trigger, timeout)
        if hasattr(self._scene, "at_time"):  # a moving scene (the belt) is drawn at the frame's own time
            self._scene.at_time((capture_mono_ns - self._t0_ns) / 1e9)
        settings, pose, angle, w2c = self._snapshot()
        # noise-free render: identical inputs hit the scene's render cache, so a still pose costs nothing
        render = self._scene.render(
            self._camera,
            w2c,
            turntable_deg=angle,
            outputs=("color", "depth"),
            exposure_gain=self._brightness(settings),
        )
        color = self._color_noise.apply(render.color)
        depth_clean = self._clean_depth_mm(render)
        depth = self._depth_noise.apply(depth_clean, mask=self._valid_mask)
        capture_ns = capture_mono_ns - time.monotonic_ns() + time.time_ns()
        frames = {
            "color": Frame("color", color, capture_ns, seq, device_ts_ns=capture_mono_ns),
            "depth": Frame(
                "depth", depth, capture_ns, seq, device_ts_ns=capture_mono_ns, extra={"depth_scale_m": 0.001}
            ),
        }
        extra = {
            "camera_pose": {"world_to_cam": w2c.tolist()},
            "hardware_id": self.hardware_id,
            "depth_units": "mm",
            "aligned_to": "color",
            "dropped_total": self.dropped,
            "connection_epoch": self.epoch,
        }
        if self.options.imu and hasattr(self._scene, "imu_between"):  # a moving vehicle's own IMU
            extra["imu"] = self._scene_imu(previous_tick_ns, capture_mono_ns)
        elif self.options.imu:
            extra["imu"] = self._imu_samples(w2c, previous_tick_ns, capture_mono_ns)
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames=frames,
            settings=settings.to_dict(),
            intrinsics=self._intrinsics(),
            ground_truth=self._scene.ground_truth(turntable_deg=angle),
            extra=extra,
        )

    def _clean_depth_mm(self, render: Any) -> np.ndarray:
        """Depth in mm for a render, memoised by render identity (the cache hands back the same array)."""
        key = id(render.depth)
        if getattr(self, "_depth_key", None) != key:
            self._depth_mm = depth_to_mm(render.depth, self.options.min_depth_m, self.options.max_depth_m)
            self._valid_mask = (self._depth_mm > 0).astype(np.uint8)
            self._depth_key = key
            self._depth_ref = render.depth  # keep it alive so its id cannot be reused
        return self._depth_mm
