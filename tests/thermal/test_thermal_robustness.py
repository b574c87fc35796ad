"""Canopy CWSI with the thermal camera 12-20 cm from the colour camera, over canopies of varied
height; and self-checks that flag a capture whose registration or references cannot hold it."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.sim.thermal import (
    SimThermalCameraOptions,
    calibration_records,
    render_gantry_capture,
    thermal_from_colour_matrix,
    varied_thermal_mount,
)
from agent.errors import ReconstructionError
from host.thermal import FusionGeometry, ThermalConfig, process_capture

# the gantry resolution: at half of it the stereo covers too little of the canopy and the capture is
# (rightly) flagged by its coverage check
WIDTH, HEIGHT, FX = 1280, 720, 1000.0
DRIFT = thermal_from_colour_matrix((0.002, -0.001, 0.0), (0.2, -0.25, 0.1))


def _geometry(capture: dict, thermal_from_left: np.ndarray) -> FusionGeometry:
    """What the host would load: the rectified pair and a thermal calibration (``thermal_from_left``)."""
    return FusionGeometry.from_calibrations(*calibration_records(capture, thermal_from_left))


@pytest.fixture(scope="module")
def offset_capture() -> dict:
    mount = varied_thermal_mount(np.random.default_rng(21))
    assert 0.12 <= np.linalg.norm(mount["offset_m"][:2]) <= 0.20
    options = SimThermalCameraOptions(seed=4, **mount)
    return render_gantry_capture(
        4, width=WIDTH, height=HEIGHT, fx=FX, thermal=options, scene_params={"varied": True}
    )


def test_offset_thermal_camera_gives_canopy_cwsi(offset_capture):
    capture = offset_capture
    assert np.linalg.norm(capture["thermal_from_left"][:3, 3]) >= 0.12
    believed = np.linalg.inv(DRIFT) @ capture["thermal_from_left"]  # calibrated, then knocked a little
    truth = capture["ground_truth"]["canopy"]
    result = process_capture(
        capture["left"],
        capture["right"],
        capture["thermal"],
        _geometry(capture, believed),
        truth["air_temp_c"],
        ThermalConfig(),
    )
    summary = result.summary
    assert summary["trustworthy"], summary["reasons"]
    assert all(check["passed"] for check in summary["quality"].values())
    assert summary["canopy_cwsi"] == pytest.approx(truth["canopy_cwsi"], abs=0.015)
    # the area mean of the canopy the colour camera sees, against the same quantity's truth
    assert summary["canopy_cwsi"] == pytest.approx(_visible_canopy_cwsi(capture), abs=0.01)
    assert summary["t_wet_c"] == pytest.approx(truth["wet_ref_temp_c"], abs=0.2)


def _visible_canopy_cwsi(capture: dict) -> float:
    """CWSI of the leaf surface the colour camera sees (true temperatures, footprint depth^2)."""
    truth = capture["ground_truth"]["canopy"]
    leaves = np.isin(capture["left_object_id"], [leaf["object_id"] for leaf in truth["leaves"]])
    mean_t = np.average(capture["left_temperature"][leaves], weights=capture["left_depth"][leaves] ** 2)
    return (mean_t - truth["wet_ref_temp_c"]) / (truth["dry_ref_temp_c"] - truth["wet_ref_temp_c"])


def _without_plants(capture: dict, plants: list[int]) -> np.ndarray:
    """The thermal image with no reading over the given plants (as beyond its view: NaN)."""
    thermal = capture["thermal"].copy()
    cam, w2t = capture["thermal_camera"], capture["world_to_thermal"]
    rows, cols = np.indices(thermal.shape)
    for plant in (capture["ground_truth"]["canopy"]["plants"][k] for k in plants):
        centre = np.append(np.asarray(plant["pot_centre_m"][:2]), plant["top_z_m"] - 0.05)
        x, y, z = w2t[:3, :3] @ centre + w2t[:3, 3]
        u, v, radius = cam["fx"] * x / z + cam["cx"], cam["fy"] * y / z + cam["cy"], cam["fx"] * 0.16 / z
        thermal[(cols - u) ** 2 + (rows - v) ** 2 <= radius**2] = np.nan
    return thermal


def test_plants_the_thermal_camera_did_not_see_flag_the_canopy_mean(offset_capture):
    """Two of six plants without a thermal reading: their share of the canopy is unmeasured and the
    canopy CWSI (of the four others) must not come back trustworthy; the plants seen keep their own."""
    capture = offset_capture
    believed = np.linalg.inv(DRIFT) @ capture["thermal_from_left"]
    result = process_capture(
        capture["left"],
        capture["right"],
        _without_plants(capture, [0, 1]),
        _geometry(capture, believed),
        capture["ground_truth"]["canopy"]["air_temp_c"],
        ThermalConfig(),
    )
    summary = result.summary
    assert not summary["trustworthy"]
    assert not summary["quality"]["canopy_area_measured"]["passed"], summary["quality"]
    assert any(reason.startswith("canopy_area_measured") for reason in summary["reasons"])


def test_calibration_that_misses_the_mount_is_flagged_or_refused(offset_capture):
    """The host believes the thermal camera sits where the default mount has it (6.5 cm beside the
    colour camera) while it is 12-20 cm away: the projection is off by tens of pixels, and the
    capture must not come back as a trustworthy CWSI."""
    capture = offset_capture
    wrong = thermal_from_colour_matrix((-0.065, 0.01, 0.0), (0.4, -0.6, 0.3))
    try:
        result = process_capture(
            capture["left"],
            capture["right"],
            capture["thermal"],
            _geometry(capture, wrong),
            capture["ground_truth"]["canopy"]["air_temp_c"],
            ThermalConfig(),
        )
    except ReconstructionError as exc:
        assert str(exc)
        return
    summary = result.summary
    assert not summary["trustworthy"] and summary["reasons"]
    failed = {name for name, check in summary["quality"].items() if not check["passed"]}
    assert failed & {"registration_ssim", "registration_offset_px", "canopy_seen_in_thermal"}
