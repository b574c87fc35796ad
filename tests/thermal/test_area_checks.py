"""The canopy mean as an area mean of the canopy the colour camera sees, and the self-checks that say
when the points cannot carry it (``host.thermal.area``, ``capture_quality``): fast, on arrays."""

from __future__ import annotations

import numpy as np
import pytest

from host.thermal import ThermalConfig, WetReference, capture_quality
from host.thermal.area import canopy_area_weights, edge_distance_px, stratum_image
from host.thermal.registration import Registration


def _two_plants() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 40x80 canopy: plant 1 on the left half (cool), plant 2 on the right half (warm), 1 m away."""
    canopy = np.zeros((40, 80), bool)
    canopy[5:35, 5:35] = canopy[5:35, 45:75] = True
    labels = np.zeros((40, 80), np.int32)
    labels[:, :40][canopy[:, :40]] = 1
    labels[:, 40:][canopy[:, 40:]] = 2
    return canopy, labels, np.ones((40, 80))


@pytest.mark.parametrize(
    "tile_px", [80, 10]
)  # one tile (strata = plants), or tiles: cols 5-20 of 5-35 measured
def test_a_plant_that_lost_most_of_its_points_keeps_its_share_of_the_canopy(tile_px):
    canopy, labels, depth = _two_plants()
    temperature = np.where(labels == 1, 20.0, 26.0)
    # the thermal camera saw only a quarter of the cool plant (the rest beyond its view), all the warm one
    seen = canopy & ((labels == 2) | (np.indices(canopy.shape)[1] < 12))
    pixels = np.argwhere(seen)
    values = temperature[seen]
    plain = values.mean()
    assert plain > 24.0  # the point mean leans on the warm plant
    strata = stratum_image(canopy, labels, tile_px)
    area = canopy_area_weights(strata, labels, depth, pixels, np.ones(len(pixels)))
    assert np.average(values, weights=area.weights) == pytest.approx(23.0)  # half the area each
    assert area.measured_share == pytest.approx(1.0)
    assert area.min_plant_measured == pytest.approx(1.0 if tile_px == 80 else 15 / 30, abs=0.01)


def test_strata_without_a_temperature_are_counted_as_unmeasured_area():
    canopy, labels, depth = _two_plants()
    seen = canopy & (labels == 2)
    area = canopy_area_weights(
        stratum_image(canopy, labels, 10), labels, depth, np.argwhere(seen), np.ones(seen.sum())
    )
    assert area.measured_share == pytest.approx(0.5, abs=0.01)
    assert area.strata_measured < area.strata


def test_footprint_weights_follow_depth_squared():
    canopy = np.ones((10, 20), bool)
    labels = np.ones((10, 20), np.int32)
    depth = np.where(np.indices((10, 20))[1] < 10, 1.0, 2.0)  # right half twice as far: 4x the footprint
    pixels = np.argwhere(canopy)
    strata = stratum_image(canopy, labels, 10)
    area = canopy_area_weights(strata, labels, depth, pixels, depth[canopy])
    right = pixels[:, 1] >= 10
    assert area.weights[right].sum() / area.weights[~right].sum() == pytest.approx(4.0)


def test_edge_distance_marks_samples_beside_the_canopy_edge():
    mask = np.zeros((30, 30), bool)
    mask[5:25, 5:25] = True
    distance = edge_distance_px(np.array([[15.0, 15.0], [5.0, 15.0], [2.0, 2.0], [29.0, 15.0]]), mask)
    assert distance[0] >= 9 and distance[1] <= 1.0 and distance[2] == 0
    assert distance[3] == 0  # outside the canopy


def _quality(**overrides):
    registration = Registration(np.eye(3), (0.5, -0.3), 0.6, 0.5, 200, 150, 120, 1.0)
    counts = {
        "canopy_seen": 900,
        "canopy_points": 1000,
        "canopy_stereo_pixels": 950,
        "canopy_pixels": 1000,
        "min_plant_coverage": 0.9,
        "below_wet_share": 0.0,
        "canopy_area_measured": 0.98,
        "min_plant_area_measured": 0.95,
        "area_weighting_shift_cwsi": -0.004,
        "mixed_pixel_shift_cwsi": 0.002,
        "occluded_in_thermal_share": 0.06,
    }
    counts.update(overrides)
    wet = WetReference(18.0, 0.05, (0, 0, 21, 21), "detected")
    return capture_quality(registration, counts, 0.15, wet, 32.0, ThermalConfig())


def test_good_evidence_passes_every_check():
    quality, reasons = _quality()
    assert reasons == []
    assert all(check["passed"] for check in quality.values())


@pytest.mark.parametrize(
    "name, value",
    [
        ("canopy_area_measured", 0.6),
        ("min_plant_area_measured", 0.2),
        ("area_weighting_shift_cwsi", -0.05),
        ("mixed_pixel_shift_cwsi", 0.03),
        ("mixed_pixel_shift_cwsi", float("nan")),  # no sample away from the edge at all
        ("occluded_in_thermal_share", 0.5),
    ],
)
def test_evidence_that_cannot_carry_the_mean_fails_its_check_with_a_reason(name, value):
    quality, reasons = _quality(**{name: value})
    assert not quality[name]["passed"]
    assert len(reasons) == 1 and reasons[0].startswith(name)
