"""The table top and the rig fitted together to the table's outline (host.turntable_table)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from host.scale import TurntableRig, rig_from_params, rig_params
from host.turntable_table import fit_rim, fit_table_with_rig, static_region

MATRIX = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
TRUE = np.array([math.radians(110.0), math.radians(-90.0), math.radians(-90.0)])
Z, RADIUS, THICKNESS = -0.307, 0.125, 0.0167  # the default potted plant's table in model units
RIM_HEIGHT, RIM_RADIUS = 0.081, 0.048  # its pot's


def _rig(params) -> TurntableRig:
    pose = rig_from_params(params, 0.5)
    return TurntableRig(pose, pose[:3, 2].copy(), 0.5, 0.0, 0, 0)


def _drawn_table(hidden_deg: float = 0.0, pot: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(static region, edges) of a table seen on the true rig: the top lighter than its side, and a
    pot-like box hiding the middle of the far edge when ``hidden_deg`` > 0, or a round pot (rim
    RIM_RADIUS at RIM_HEIGHT above the table, foot 3/4 as wide)."""
    pose = rig_from_params(TRUE, 0.5)
    ring = np.linspace(0, 2 * np.pi, 720, endpoint=False)

    def outline(z: float, radius: float = RADIUS) -> np.ndarray:
        points = np.column_stack([radius * np.cos(ring), radius * np.sin(ring), np.full_like(ring, z)])
        cam = points @ pose[:3, :3].T + pose[:3, 3]
        uv = cam[:, :2] / cam[:, 2:3] * [500.0, 500.0] + [319.5, 179.5]
        return np.round(uv * 8).astype(np.int32)  # 3 bits of sub-pixel precision

    image = np.full((360, 640), 220, np.uint8)
    top, bottom = outline(Z), outline(Z - THICKNESS)
    side = cv2.convexHull(np.concatenate([top, bottom]))
    cv2.fillPoly(image, [side], 60, cv2.LINE_AA, 3)
    cv2.fillPoly(image, [top], 110, cv2.LINE_AA, 3)
    if hidden_deg:
        centre = np.mean(top, axis=0) / 8
        half = 40
        cv2.rectangle(image, (int(centre[0] - half), 150), (int(centre[0] + half), int(centre[1])), 150, -1)
    if pot:
        rim, foot = outline(Z + RIM_HEIGHT, RIM_RADIUS), outline(Z, 0.75 * RIM_RADIUS)
        cv2.fillPoly(image, [cv2.convexHull(np.concatenate([rim, foot]))], 150, cv2.LINE_AA, 3)
    region = image < 200
    edges = cv2.Canny(cv2.GaussianBlur(image, (0, 0), 1.0), 10, 30) > 0
    return region, edges


@pytest.mark.parametrize("offset_deg", [(2.0, 0.0, 0.0), (-2.5, 1.5, 1.0)])
def test_rig_and_table_recovered_from_the_tables_outline(offset_deg):
    region, edges = _drawn_table(hidden_deg=30.0)
    start = _rig(TRUE + np.radians(offset_deg))
    fit = fit_table_with_rig(region, start, MATRIX, 1.05 * Z, 0.97 * RADIUS, edges=edges)
    axis_error = math.degrees(math.acos(np.clip(fit.rig.axis_in_camera @ _rig(TRUE).axis_in_camera, -1, 1)))
    assert axis_error < 0.3
    assert fit.z == pytest.approx(Z, rel=0.02) and fit.radius == pytest.approx(RADIUS, rel=0.02)
    assert fit.rms_px < 1.0 and fit.support > 0.6
    assert fit.rig.source == "table"


def test_static_region_is_what_every_view_holds():
    a = np.zeros((4, 4), bool)
    a[1:3, 1:3] = True
    b = a.copy()
    b[0, 0] = True
    assert static_region({"a": a, "b": b}).tolist() == a.tolist()
    # rig_params round-trips the rig the fit returns
    assert np.allclose(rig_params(rig_from_params(TRUE, 0.5)), TRUE)


def test_pot_rim_fitted_on_the_static_outline_above_the_table():
    region, _ = _drawn_table(pot=True)
    rim = fit_rim(region, _rig(TRUE), MATRIX, Z, RADIUS)
    assert rim is not None and rim.support > 0.8
    assert rim.z - Z == pytest.approx(RIM_HEIGHT, rel=0.03)
    assert rim.radius == pytest.approx(RIM_RADIUS, rel=0.02)
    # no pot on the table: nothing round above it
    bare, _ = _drawn_table()
    assert fit_rim(bare, _rig(TRUE), MATRIX, Z, RADIUS) is None
