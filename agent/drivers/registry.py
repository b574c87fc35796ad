"""Driver registry: the config's ``driver = "..."`` kind -> the class that implements it.

Entries are import paths, imported only when a rig uses them, so an agent without depthai (or a board
without libgpiod) still loads every other driver. A driver class has:

- ``role``: a ``Role`` (camera, turntable, stage, strobe, sensor); the class satisfies that role's
  protocol in ``base.ROLE_PROTOCOLS`` (checked for every entry by tests/drivers/test_conformance.py)
- ``Options``: a pydantic model (``extra="forbid"``) of its config options
- ``__init__(self, name: str, options: Options, ctx: DeviceContext)``
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from agent.drivers.base import Devices, Role, role_of
from agent.drivers.contract import contract_problems
from agent.errors import DeviceError, DeviceUnavailable

DRIVERS: dict[str, str] = {
    # simulated rig (the default config)
    "sim.turntable": "agent.drivers.sim.turntable:SimTurntable",
    "sim.gantry": "agent.drivers.sim.gantry:SimGantry",
    "sim.camera": "agent.drivers.sim.camera:SimCamera",
    "sim.stereo": "agent.drivers.sim.camera:SimStereoCamera",
    "sim.rgbd": "agent.drivers.sim.camera:SimRGBDCamera",
    "sim.thermal": "agent.drivers.sim.thermal:SimThermalCamera",
    "sim.strobe": "agent.drivers.sim.strobe:SimStrobe",
    "sim.sensor": "agent.drivers.sim.sensor:SimEnvironmentSensor",
    # serial hardware
    "grbl.gantry": "agent.drivers.grbl:GrblGantry",
    "mcu.gantry": "agent.drivers.mcu_gantry:McuGantry",
    "mcu.turntable": "agent.drivers.mcu_turntable:McuTurntable",
    "mcu.strobe": "agent.drivers.mcu_strobe:McuStrobe",
    "mcu.sensor": "agent.drivers.mcu_sensor:McuEnvironmentSensor",
    "ir.turntable": "agent.drivers.ir_turntable:IrTurntable",
    "gpio.strobe": "agent.drivers.gpio_strobe:GpioStrobe",
    # cameras
    "opencv.uvc": "agent.drivers.opencv_camera:OpenCVCamera",
    "opencv.sbs_stereo": "agent.drivers.opencv_camera:SideBySideStereoCamera",
    "oak.rgbd": "agent.drivers.oak:OakCamera",
    "realsense.rgbd": "agent.drivers.realsense:RealsenseCamera",
    "thermal.y16": "agent.drivers.thermal:Y16ThermalCamera",
    "thermal.folder": "agent.drivers.thermal:FolderThermalCamera",
    "thermal.flir_jpeg": "agent.drivers.thermal:FlirJpegThermalCamera",
    "picamera": "agent.drivers.picamera:PiCamera",
}

ROLES = tuple(Role)


def driver_class(kind: str) -> type:
    """Import and return the class for a driver kind. Raises ``KeyError`` for unknown kinds."""
    path = DRIVERS[kind]
    module_name, _, class_name = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DeviceUnavailable(kind, f"driver module {module_name} cannot be imported: {exc}") from exc
    try:
        cls = getattr(module, class_name)
    except AttributeError as exc:
        raise DeviceUnavailable(kind, f"{module_name} has no driver class {class_name}") from exc
    problems = contract_problems(cls)
    if problems:  # a broken driver is refused when it is loaded, not halfway through a run
        raise DeviceUnavailable(kind, f"{class_name} breaks the device contract: {'; '.join(problems)}")
    return cls


@dataclass
class DeviceContext:
    """What a driver may know of the rest of the rig (e.g. a sim camera reads the sim stage's pose)."""

    rig_id: str
    devices: Devices = field(default_factory=dict)

    def device(self, name: str, role: Role | None = None, *, asker: str = "?") -> Any:
        try:
            dev = self.devices[name]
        except KeyError:
            raise DeviceError(asker, f"refers to device {name!r}, which is not in this rig") from None
        if role is not None and role_of(dev) != role:
            raise DeviceError(asker, f"device {name!r} is a {role_of(dev) or '?'}, not a {role}")
        return dev


def build_devices(config: Any) -> Devices:
    """Instantiate (not open) every configured device, in config order."""
    ctx = DeviceContext(rig_id=config.rig.id)
    for name, section in config.devices.items():
        cls = driver_class(section.driver)
        ctx.devices[name] = cls(name, section.options, ctx)
    return ctx.devices
