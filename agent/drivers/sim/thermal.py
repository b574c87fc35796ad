"""Simulated thermal camera: temperatures rendered from the rig pose with the scene's temperature field.

The camera sits at a fixed, known pose beside the scene's default colour camera (the left camera of a
simulated stereo pair, or ``sim.camera``): ``thermal_from_colour`` maps points from that colour camera's
frame into the thermal camera's frame. A gantry stage moves both together. Frames are float32 degC,
quantised to the configured resolution (0.1 degC, like the gantry rig's camera), with sensor noise;
every frame set carries the scene's ground truth, the thermal intrinsics and the true geometry.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CameraSettings, Frame, FrameSet, Role, SafeStateMixin, Trigger
from agent.drivers.thermal import false_colour
from agent.errors import DeviceError, DeviceRejected, DeviceTimeout


def rotation_from_euler_deg(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz @ Ry @ Rx (small mounting angles, degrees)."""
    ax, ay, az = (math.radians(v) for v in (rx, ry, rz))
    rot_x = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    rot_y = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rot_z = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def thermal_from_colour_matrix(offset_m, rotation_deg) -> np.ndarray:
    """4x4 transform colour-camera frame -> thermal-camera frame for a thermal camera whose centre sits
    at ``offset_m`` in the colour camera frame, turned by ``rotation_deg`` (x, y, z) relative to it."""
    rot = rotation_from_euler_deg(*rotation_deg).T  # rotation of the thermal axes, expressed as a map
    centre = np.asarray(offset_m, dtype=float)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ centre
    return out


def varied_thermal_mount(
    rng: np.random.Generator,
    distance_m: tuple[float, float] = (0.12, 0.20),
    max_rotation_deg: float = 3.0,
    aim_distance_m: float = 1.2,
) -> dict[str, tuple[float, float, float]]:
    """A thermal camera mounted ``distance_m`` from the colour camera in any direction of its image
    plane (beside, above or below it, on its own bracket), toed in to look at the colour camera's view
    centre ``aim_distance_m`` away as a rig builder aims it, then off that aim by up to
    ``max_rotation_deg`` about each axis (bracket tolerance): ``{"offset_m", "rotation_deg"}``."""
    angle = rng.uniform(0, 2 * np.pi)
    distance = rng.uniform(*distance_m)
    offset = np.array([distance * np.cos(angle), distance * np.sin(angle), rng.uniform(-0.01, 0.01)])
    # toe-in: the thermal z axis through the aim point; R = Rz Ry Rx, so a turn about y then x
    to_aim = np.array([0.0, 0.0, aim_distance_m]) - offset
    yaw = math.degrees(math.atan2(to_aim[0], to_aim[2]))
    pitch = -math.degrees(math.atan2(to_aim[1], math.hypot(to_aim[0], to_aim[2])))
    error = rng.uniform(-max_rotation_deg, max_rotation_deg, 3)
    rotation = (float(pitch + error[0]), float(yaw + error[1]), float(error[2]))
    return {"offset_m": tuple(float(v) for v in offset), "rotation_deg": rotation}


class SimThermalCameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scene: str = "canopy"
    seed: int = Field(default=0, ge=0, le=2**32 - 1)
    stage: str | None = Field(default=None, description="gantry or turntable whose pose moves the view")
    width: int = Field(default=384, ge=16, le=4096)
    height: int = Field(default=288, ge=16, le=4096)
    fx: float = Field(default=400.0, gt=0, description="focal length, thermal pixels")
    offset_m: tuple[float, float, float] = Field(
        default=(-0.065, 0.01, 0.0), description="thermal camera centre in the colour camera frame"
    )
    rotation_deg: tuple[float, float, float] = Field(default=(0.4, -0.6, 0.3))
    resolution_c: float = Field(default=0.1, ge=0, le=1, description="output quantisation (0 = none)")
    noise_c: float = Field(default=0.05, ge=0, le=5, description="sensor noise, degC std")
    preview: bool = True
    hardware_id: str | None = None
    fail_every: int | None = Field(
        default=None, ge=1, description="fault injection: every Nth grab times out"
    )

    def device_refs(self) -> dict[str, str | None]:
        return {"stage": self.stage}


class SimThermalCamera(SafeStateMixin):
    """A radiometric thermal camera (384x288, 0.1 degC) looking at the simulated scene."""

    role = Role.CAMERA
    Options = SimThermalCameraOptions
    streams: tuple[str, ...] = ("thermal", "preview")

    def __init__(self, name: str, options: SimThermalCameraOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self.ctx = ctx
        self.hardware_id = options.hardware_id or f"sim:{name}:{options.scene}:{options.seed}"
        self._scene = None
        self._camera = None
        self._colour_w2c = None
        self.thermal_from_colour = thermal_from_colour_matrix(options.offset_m, options.rotation_deg)
        self._settings = CameraSettings(width=options.width, height=options.height, trigger_mode="software")
        self._sequence = itertools.count()
        self._grabs = 0
        self.dropped = 0
        self._lock = threading.Lock()
        self._open = False

    def open(self) -> None:
        from agent.drivers.sim.scene import PinholeCamera, default_camera_for, make_scene

        self._scene = make_scene(self.options.scene, seed=self.options.seed)
        _colour_camera, colour_w2c = default_camera_for(self.options.scene)
        self._colour_w2c = np.asarray(colour_w2c, dtype=np.float64)
        self._camera = PinholeCamera.from_fov(self.options.width, self.options.height, self.options.fx)
        self._open = True

    def close(self) -> None:
        self._open = False

    def probe(self) -> dict[str, Any]:
        return {
            "device": self.name,
            "kind": "sim.thermal",
            "hardware_id": self.hardware_id,
            "state": "open" if self._open else "closed",
            "scene": self.options.scene,
            "resolution": [self.options.width, self.options.height],
        }

    def health(self) -> dict[str, Any]:
        return {"ok": self._open, "grabs": self._grabs, "dropped": self.dropped}

    def settings(self) -> CameraSettings:
        return CameraSettings(**self._settings.__dict__)

    def configure(self, settings: CameraSettings) -> CameraSettings:
        for key in ("exposure_us", "gain", "white_balance_k", "auto_exposure", "auto_white_balance"):
            if getattr(settings, key) is not None:
                raise DeviceRejected(self.name, f"{key} cannot be set on a radiometric thermal camera")
        if (settings.width not in (None, self.options.width)) or (
            settings.height not in (None, self.options.height)
        ):
            raise DeviceRejected(
                self.name, "the simulated thermal camera's resolution is fixed by its config"
            )
        with self._lock:
            self._settings = self._settings.merged(settings)
        return self.settings()

    def _stage_pose(self) -> dict[str, Any]:
        if self.options.stage is None or self.ctx is None:
            return {}
        return self.ctx.device(self.options.stage, asker=self.name).pose()

    def colour_view(self, pose: dict[str, Any]) -> np.ndarray:
        """World-to-colour-camera at a stage pose (the same rule as the sim colour cameras)."""
        w2c = self._colour_w2c.copy()
        if "x_mm" in pose:
            offset = np.array([pose["x_mm"], pose["y_mm"], pose["z_mm"]]) / 1000.0
            w2c[:3, 3] -= w2c[:3, :3] @ offset
        return w2c

    def render(self, pose: dict[str, Any], noise_seed: int | None) -> tuple[np.ndarray, np.ndarray]:
        """(temperature degC float32, world_to_thermal) at a stage pose."""
        w2t = self.thermal_from_colour @ self.colour_view(pose)
        angle = float(pose.get("turntable_deg", 0.0))
        render = self._scene.render(
            self._camera,
            w2t,
            turntable_deg=angle,
            outputs=("temperature",),
            noise_seed=noise_seed,
            thermal_noise_c=self.options.noise_c,
        )
        temperature = np.asarray(render.temperature, dtype=np.float32)
        if self.options.resolution_c > 0:
            step = np.float32(self.options.resolution_c)
            temperature = (np.round(temperature / step) * step).astype(np.float32)
        return temperature, w2t

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        if not self._open:
            raise DeviceError(self.name, "camera is not open")
        self._grabs += 1
        if self.options.fail_every and self._grabs % self.options.fail_every == 0:
            self.dropped += 1
            raise DeviceTimeout(self.name, f"no frame within {timeout:.2f} s (injected fault)")
        pose = self._stage_pose()
        t0 = time.monotonic()
        temperature, w2t = self.render(pose, (self.options.seed * 1_000_003 + 7919 * self._grabs) % 2**31)
        if time.monotonic() - t0 > timeout:
            self.dropped += 1
            raise DeviceTimeout(self.name, f"render took longer than the {timeout:.2f} s grab timeout")
        capture_ns = time.time_ns()
        seq = next(self._sequence)
        frames = {
            "thermal": Frame(
                stream="thermal",
                image=temperature,
                capture_ns=capture_ns,
                sequence=seq,
                extra={"units": "degC", "resolution_c": self.options.resolution_c},
            )
        }
        if self.options.preview:
            frames["preview"] = Frame(
                stream="preview",
                image=false_colour(temperature),
                capture_ns=capture_ns,
                sequence=seq,
                extra={"preview_of": "thermal", "palette": "inferno"},
            )
        truth = self._scene.ground_truth(turntable_deg=float(pose.get("turntable_deg", 0.0)))
        truth["thermal_geometry"] = {
            "thermal_from_colour": self.thermal_from_colour.tolist(),
            "colour_reference": "default camera of the scene (left camera of the simulated stereo pair)",
            "world_to_thermal": w2t.tolist(),
        }
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames=frames,
            settings=self.settings().to_dict(),
            intrinsics=self._camera.to_dict(),
            ground_truth=truth,
            extra={"camera_pose": {"world_to_cam": w2t.tolist()}, "hardware_id": self.hardware_id},
        )


def render_gantry_capture(
    seed: int = 0,
    *,
    width: int = 1280,
    height: int = 720,
    fx: float = 1000.0,
    baseline_m: float = 0.06,
    gantry_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    thermal: SimThermalCameraOptions | None = None,
    scene_params: dict | None = None,
    noise_seed: int | None = 1,
) -> dict[str, Any]:
    """One simulated gantry capture: a rectified colour pair and a thermal image of the same canopy scene
    from one gantry position, plus everything true about it (for tests and benchmarks).

    Returns ``left``/``right`` (RGB), ``thermal`` (degC), the true geometry (``thermal_from_left``,
    thermal intrinsics, colour intrinsics, baseline), the true left depth and left-view temperature, and
    the scene's ground truth.
    """
    from agent.drivers.sim.scene import PinholeCamera, make_scene

    options = thermal or SimThermalCameraOptions(seed=seed)
    camera = SimThermalCamera("thermal", options.model_copy(update={"seed": seed}), None)
    camera.open()
    if scene_params:
        camera._scene = make_scene(options.scene, seed=seed, **scene_params)
    scene = camera._scene
    pose = {"x_mm": gantry_mm[0], "y_mm": gantry_mm[1], "z_mm": gantry_mm[2]}
    colour = PinholeCamera.from_fov(width, height, fx)
    w2l = camera.colour_view(pose)
    w2r = w2l.copy()
    w2r[0, 3] -= baseline_m  # right camera centre sits baseline_m along the left camera's +x
    left = scene.render(
        colour, w2l, outputs=("color", "depth", "temperature", "object_id"), noise_seed=noise_seed
    )
    right = scene.render(
        colour, w2r, outputs=("color",), noise_seed=None if noise_seed is None else noise_seed + 1
    )
    temperature, w2t = camera.render(pose, None if noise_seed is None else noise_seed + 2)
    return {
        "left": np.array(left.color),
        "right": np.array(right.color),
        "thermal": temperature,
        "left_depth": np.array(left.depth),
        "left_temperature": np.array(left.temperature),
        "left_object_id": np.array(left.object_id),
        "colour_camera": colour.to_dict(),
        "thermal_camera": camera._camera.to_dict(),
        "thermal_from_left": camera.thermal_from_colour,
        "world_to_left": w2l,
        "world_to_thermal": w2t,
        "baseline_m": baseline_m,
        "ground_truth": scene.ground_truth(),
        "scene": scene,
    }


def calibration_records(capture: dict[str, Any], thermal_from_left: np.ndarray) -> tuple[dict, dict]:
    """The (stereo, thermal) calibration records a host loads for a ``render_gantry_capture``: the
    rectified pair as it is, and the thermal camera at ``thermal_from_left`` (the true mount, or one a
    calibration got slightly wrong), in the form ``host.thermal.FusionGeometry.from_calibrations`` takes."""
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    stereo = {
        "rectified": True,
        "image_size": [cc["width"], cc["height"]],
        "fx": cc["fx"],
        "cx": cc["cx"],
        "cy": cc["cy"],
        "baseline_m": capture["baseline_m"],
    }
    thermal = {
        "K": [[tc["fx"], 0, tc["cx"]], [0, tc["fy"], tc["cy"]], [0, 0, 1]],
        "dist": [0] * 5,
        "image_size": [tc["width"], tc["height"]],
        "R": np.asarray(thermal_from_left)[:3, :3].tolist(),
        "T": np.asarray(thermal_from_left)[:3, 3].tolist(),
    }
    return stereo, thermal
