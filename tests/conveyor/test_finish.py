"""Issue 17: the finishing step of a registration and the checks on its rotation. The point-to-plane
optimum of a partial view with a fusion error on one flank sits degrees off; the skin's own pattern
(coloured ICP on the band-passed skin signals, translation refitted on the surface) brings it back; the
self-check sees how firmly the view pins the rotation."""

from __future__ import annotations

import numpy as np
import pytest

from host.registration import core
from host.registration import geometry as g
from host.registration.checks import rotation_jackknife_deg
from tests.conveyor.test_registration import _partial_and_twin


def _flank_error(partial: np.ndarray, lift_m: float) -> np.ndarray:
    """The partial view with its -x quarter lifted by ``lift_m``: a band of the fused cloud off the
    surface, as a flank seen edge-on leaves it."""
    out = partial.copy()
    span = partial[:, 0].max() - partial[:, 0].min()
    out[partial[:, 0] < partial[:, 0].min() + 0.25 * span, 2] += lift_m
    return out


def _scene(partial, pc, twin, tc):
    return core._prepare(partial, pc, twin, tc, core.RegistrationOptions())


def test_the_skin_finish_pulls_back_a_geometric_optimum_a_flank_pulled_off():
    partial, pc, twin, tc, truth = _partial_and_twin(75, pin=True)
    s = _scene(_flank_error(partial, 0.002), pc, twin, tc)
    geometric, _, _ = g.refine(s.src, s.dst, truth, 0.003)
    finished, parting = core.finish_parts(s, geometric, core.RegistrationOptions())
    before, after = g.rotation_deg(geometric, truth), g.rotation_deg(finished, truth)
    assert before > 1.0, before  # the flank does pull the shape's optimum away
    assert parting > 0.5  # the skin sees it (and the finish meets it halfway: within 2 deg)
    assert after < 0.85 * before, (before, after)
    # the position still comes from the surface: the finish does not float the view off it
    fit_geo = g.dense_fit(np.asarray(s.src.points), s.dst_points, geometric, 0.003)
    fit_fin = g.dense_fit(np.asarray(s.src.points), s.dst_points, finished, 0.003)
    assert fit_fin[1] <= 1.1 * fit_geo[1] and fit_fin[0] >= fit_geo[0] - 0.02


def test_translation_refit_puts_a_view_back_on_the_surface():
    partial, pc, twin, tc, truth = _partial_and_twin(76, pin=False)
    s = _scene(partial, pc, twin, tc)
    off = truth.copy()
    off[:3, 3] += truth[:3, :3] @ np.array([0.0, 0.0, 0.0012])  # 1.2 mm along the view axis
    back = g.refit_translation(s.src, s.dst, off, 0.003)
    assert np.allclose(back[:3, :3], off[:3, :3])
    assert np.linalg.norm(back[:3, 3] - truth[:3, 3]) < 0.0004


def test_the_jackknife_sees_a_skin_that_does_not_pin_the_turn():
    """A view with a fusion error on one flank, with its textured skin and with a plain one (grey noise
    only): without a pattern the rotation rests on the shape, which the flank pulls (leaving the flank's
    sector out moves it), and the jackknife says so."""
    partial, pc, twin, tc, truth = _partial_and_twin(75, pin=False)
    partial = _flank_error(partial, 0.002)
    o = core.RegistrationOptions()
    rng = np.random.default_rng(0)
    spreads = []
    for colours in ((pc, tc), (_plain(pc, rng), _plain(tc, rng))):
        s = _scene(partial, colours[0], twin, colours[1])
        t = core.finish(s, g.refine(s.src, s.dst, truth, 0.003)[0], o)
        spreads.append(rotation_jackknife_deg(s, t, o, blocks=4)[1])
    limit = o.max_rotation_leave_out_deg  # the check passes the textured view and flags the plain one
    assert spreads[0] < limit < spreads[1] and spreads[1] > 1.5 * spreads[0], spreads


def _plain(colours: np.ndarray, rng) -> np.ndarray:
    return np.clip(rng.normal(150, 12, colours.shape), 0, 255).astype(np.uint8)


def test_shape_and_skin_parting_by_more_than_the_goal_is_flagged():
    o = core.RegistrationOptions()
    shape = g.rigid(g.rotation_about(np.array([0.3, 0.2, 1.0]), 17.0), np.array([0.01, 0.02, 0.0]))
    for turn, ok in ((1.0, True), (3.0, False)):
        skin = shape @ g.rigid(g.rotation_about(np.array([1.0, 0.0, 0.0]), turn), np.zeros(3))
        check = core.shape_skin_agreement(g.rotation_deg(shape, skin), o)
        assert check["ok"] is ok and check["value"] == pytest.approx(turn, abs=0.01)
        half = g.midpoint(shape, skin)
        assert g.rotation_deg(half, shape) == pytest.approx(turn / 2, abs=1e-6)
        assert g.rotation_deg(half, skin) == pytest.approx(turn / 2, abs=1e-6)
