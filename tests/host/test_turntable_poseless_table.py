"""The pose-less table when no circle runs along its far edge (host.turntable_poseless): fitted from
under the object's lowest sparse points, kept only when its outline supports it."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from host.turntable_poseless import _table_without_far_edge
from tests.host.test_turntable_table import MATRIX, RADIUS, TRUE, Z, _drawn_table, _rig


def _sfm(rig, rng) -> SimpleNamespace:
    """Sparse points on a pot and plant standing on the table (model units, the rig's frame)."""
    count = 200
    angle = rng.uniform(0, 2 * math.pi, count)
    radius = rng.uniform(0.0, 0.05, count)
    height = Z + rng.uniform(0.005, 0.2, count)
    points = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), height])
    return SimpleNamespace(points=points, turntable_rig=rig)


def test_table_found_from_under_the_object_when_its_far_edge_is_not():
    region, edges = _drawn_table(pot=True)
    start = _rig(TRUE + np.radians([1.5, -1.0, 0.5]))
    sfm = _sfm(start, np.random.default_rng(3))
    fit = _table_without_far_edge(sfm.points, sfm.turntable_rig, region, MATRIX, edges)
    assert fit is not None
    axis_error = math.degrees(math.acos(np.clip(fit.rig.axis_in_camera @ _rig(TRUE).axis_in_camera, -1, 1)))
    assert axis_error < 0.3
    assert fit.z == pytest.approx(Z, rel=0.02) and fit.radius == pytest.approx(RADIUS, rel=0.02)


def test_no_table_is_made_up_where_the_outline_shows_none():
    region, edges = _drawn_table(pot=True)
    blank = np.zeros_like(region)
    blank[150:200, 300:340] = True  # a box, no round table anywhere
    start = _rig(TRUE)
    sfm = _sfm(start, np.random.default_rng(4))
    fit = _table_without_far_edge(sfm.points, sfm.turntable_rig, blank, MATRIX, np.zeros_like(edges))
    assert fit is None
