"""The device contract over EVERY driver registry entry, real and simulated.

Each class declares a ``Role``, its instances pass ``isinstance`` against that role's runtime-checkable
protocol, and every protocol method has a signature the engine can call. Instances are built from a
minimal config (never opened), so no hardware or emulator is needed.
"""

from __future__ import annotations

import inspect
from typing import Any

import pytest

from agent.drivers.base import ROLE_PROTOCOLS, Device, Role, Trigger, role_of
from agent.drivers.contract import contract_problems, protocol_methods, signature_problem
from agent.drivers.registry import DRIVERS, DeviceContext, driver_class
from agent.errors import DeviceUnavailable
from tests.doors.test_numeric_policy import DRIVER_REQUIRED


def _instance(kind: str) -> Any:
    cls = driver_class(kind)
    ctx = DeviceContext(rig_id="conformance")
    ctx.devices["table"] = driver_class("sim.turntable")(
        "table", driver_class("sim.turntable").Options(), ctx
    )
    return cls(
        f"dev_{kind.replace('.', '_')}", cls.Options.model_validate(DRIVER_REQUIRED.get(kind, {})), ctx
    )


@pytest.mark.parametrize("kind", sorted(DRIVERS))
def test_every_registry_entry_satisfies_its_role_protocol(kind):
    cls = driver_class(kind)
    assert isinstance(cls.role, Role), f"{kind}: role must be a Role, not {cls.role!r}"
    assert contract_problems(cls) == [], kind
    dev = _instance(kind)
    assert role_of(dev) is cls.role
    assert isinstance(dev, Device)
    assert isinstance(dev, ROLE_PROTOCOLS[cls.role]), f"{kind} is not a {cls.role} by its protocol"
    if cls.role is Role.CAMERA:
        assert dev.streams and all(isinstance(s, str) for s in dev.streams)


def test_every_entry_with_required_options_has_sample_options():
    """A new registry entry needs its minimal options in DRIVER_REQUIRED, or the test above cannot build it."""
    needs = {
        k for k in DRIVERS if any(f.is_required() for f in driver_class(k).Options.model_fields.values())
    }
    assert needs == set(DRIVER_REQUIRED)


class _Grab:
    def grab(self, trigger: Trigger) -> None:  # no timeout: the engine's call would fail mid-run
        pass


class _Renamed:
    def rotate_to(self, angle: float, timeout: float | None = None) -> float:
        return angle


class _NoDefault:
    def rotate_to(self, angle_deg: float, timeout: float | None) -> float:
        return angle_deg


class _Extra:
    def read(self, timeout: float | None = None, channel: int = 0, *, unit: str) -> dict:
        return {}


@pytest.mark.parametrize(
    ("cls", "protocol", "method", "why"),
    [
        (_Grab, "camera", "grab", "has no parameter 'timeout'"),
        (_Renamed, "turntable", "rotate_to", "has no parameter 'angle_deg'"),
        (_NoDefault, "turntable", "rotate_to", "'timeout' needs a default"),
        (_Extra, "sensor", "read", "requires parameters the protocol does not pass: unit"),
    ],
)
def test_signature_check_names_what_is_wrong(cls, protocol, method, why):
    wanted = protocol_methods(ROLE_PROTOCOLS[Role(protocol)])[method]
    assert why in signature_problem(wanted, inspect.signature(getattr(cls, method)))


def test_a_driver_that_breaks_the_contract_is_refused_when_loaded(monkeypatch):
    import agent.drivers.sim.camera as sim_camera

    class BrokenCamera(sim_camera.SimCamera):
        def grab(self, trigger):  # type: ignore[override]  # forgot the timeout
            raise NotImplementedError

    monkeypatch.setattr(sim_camera, "BrokenCamera", BrokenCamera, raising=False)
    monkeypatch.setitem(DRIVERS, "broken.camera", "agent.drivers.sim.camera:BrokenCamera")
    with pytest.raises(
        DeviceUnavailable, match=r"breaks the device contract: grab\(\): has no parameter 'timeout'"
    ):
        driver_class("broken.camera")


def test_a_class_without_a_known_role_is_refused():
    class NoRole:
        role = "microscope"

    assert contract_problems(NoRole) == [
        "role 'microscope' is not one of camera, turntable, stage, strobe, sensor"
    ]
