"""The silhouettes as evidence on a held object's unseen bottom (host.hull_underside_evidence): under
the cap the hull is the lowest silhouette rays' tangent planes, which the object touches; a closing
ellipsoid that crosses them by more than its scatter on the seen skin is refuted, and the closure's
doubt becomes its whole extrapolation below the fitted points. What lies below the silhouettes' contact
curve changes no view: there only the ellipsoid prior speaks, and these tests pin that limit down."""

from __future__ import annotations

import numpy as np
import pytest

from host.hull_underside import close_unseen_underside
from host.hull_underside_evidence import extrapolation_below_seen, overreach_refutes, silhouette_overreach
from host.turntable import TurntableOptions
from host.turntable_checks import check_underside
from tests.host.test_hull_underside import _ellipsoid_masks, _hull, _ring
from tests.host.test_hull_underside_doubt import _cut_ellipsoid_masks

SEMI_AXES, LIFT = (0.045, 0.030, 0.025), 0.025


def test_overreach_is_a_high_percentile_of_the_crossing_over_the_unseen_columns():
    bottom = np.zeros((10, 10))
    unseen = np.zeros((10, 10), bool)
    unseen[:, :5] = True  # 50 unseen columns
    lower = np.full((10, 10), 0.001)  # the closure 1 mm above the hull everywhere
    assert silhouette_overreach(lower, bottom, unseen) == pytest.approx(-0.001)
    lower[:1, :2] = -0.002  # 2 of 50 columns cross by 2 mm: under the 95th percentile's reach
    assert silhouette_overreach(lower, bottom, unseen) < 0.0
    lower[:, :1] = -0.002  # 10 of 50 do
    assert silhouette_overreach(lower, bottom, unseen) == pytest.approx(0.002)
    lower[:, :5] = np.nan  # the ellipsoid misses every unseen column: nothing crosses
    assert silhouette_overreach(lower, bottom, unseen) == 0.0
    lower[:, 5:] = -0.01  # seen columns never count
    assert silhouette_overreach(lower, bottom, unseen) == 0.0


def test_the_silhouettes_refute_only_beyond_the_fits_own_scatter():
    assert not overreach_refutes(0.00054, 0.00042)  # good held tuning seed 3254
    assert not overreach_refutes(0.00007, 0.00035)  # 3252
    assert overreach_refutes(0.00087, 0.00009)  # the flat bottom at 30 deg
    assert not overreach_refutes(0.00025, 0.00001)  # within a voxel's interpolation
    skin = np.r_[0.007, np.linspace(0.025, 0.045, 200)]  # one stray point low (the pin's stub)
    assert 0.005 <= extrapolation_below_seen(0.020, skin) < 0.0056  # from the skin, not the stray point
    assert extrapolation_below_seen(0.030, skin) == 0.0
    assert extrapolation_below_seen(0.030, np.zeros(0)) == 0.0


def test_a_whole_held_ellipsoid_stays_inside_its_silhouettes():
    hull, poses = _hull(25.0, lift_m=LIFT)
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0)
    assert report.closed
    assert abs(report.overreach_m) < 0.2e-3  # the closure touches the tangent planes, never crosses them
    # it meets them, never short of them (nothing to lower), and the fits lowered to them agree
    assert report.touch_shift_m == 0.0 and report.doubt_m < 0.3e-3
    assert report.doubt_m == pytest.approx(max(1.5 * abs(report.overreach_m), report.fits_doubt_m))
    # it extrapolates from the lowest fitted point down to the bottom: most of the cap
    assert 0.004 < report.below_fit_m < SEMI_AXES[2]
    assert closed.vertices[:, 2].min() == pytest.approx(LIFT, abs=0.4e-3)


def test_a_refuted_closure_is_flagged_naming_the_unseen_bottom():
    from tests.host.test_hull_underside_doubt import flat_bottom_hull

    hull, poses, cut_z = flat_bottom_hull(0.6)
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0)
    closed.notes["underside_closure"] = report.summary()
    on_surface = closed.vertices[closed.vertices[:, 2] > 0.045][::5]  # sparse points: the seen part
    quality: list[str] = []
    check_underside(closed, on_surface, {"thickness_m": 0.05}, TurntableOptions(), quality)
    assert quality and "unseen bottom" in quality[0], quality
    assert report.below_fit_m > 0.004  # the range the bottom may lie in: the flat cut is inside it
    assert cut_z <= closed.vertices[:, 2].min() + report.below_fit_m + 1e-3
    # and the same check on a whole ellipsoid's closure passes
    whole, whole_poses = _hull(25.0, lift_m=LIFT)
    closed, report = close_unseen_underside(whole, whole_poses, floor_z=0.0)
    closed.notes["underside_closure"] = report.summary()
    quality = []
    check_underside(closed, on_surface, {"thickness_m": 0.05}, TurntableOptions(), quality)
    assert not quality, quality


def test_a_flat_bottom_below_the_silhouettes_contact_changes_no_view():
    """The limit of any closure: at 30 deg the lowest silhouette rays touch this ellipsoid 0.69 (long
    side) and 0.82 (short side) of its half-thickness below the centre (c cos / sqrt(a^2 sin^2 + c^2
    cos^2) at the 30 deg tangent plane); a cut 0.85 down leaves every mask the whole ellipsoid's, so the
    hull, the closure and its doubt are the whole ellipsoid's, and a bottom 3.75 mm higher cannot be
    told from it by any view. Cut 0.6 down it crosses the short side's contact: the views facing that
    side see their lowest outline rise (the case the closure flags)."""
    centre = np.array([0.0, 0.0, LIFT + SEMI_AXES[2]])
    poses = dict(list(_ring(30.0, centre).items())[::4])  # four views round, facing either side
    whole = _ellipsoid_masks(poses, centre, SEMI_AXES, 0.0)
    below = _cut_ellipsoid_masks(poses, centre, SEMI_AXES, centre[2] - 0.85 * SEMI_AXES[2])
    assert all((below[name] != whole[name]).sum() <= 2 for name in poses)  # a grazing pixel at most
    above = _cut_ellipsoid_masks(poses, centre, SEMI_AXES, centre[2] - 0.6 * SEMI_AXES[2])
    changed = [int((above[name] != whole[name]).sum()) for name in poses]
    assert max(changed) > 100, changed


def test_the_doubt_weighs_the_planes_against_the_fits():
    """Held: refuted by the planes, the whole extrapolation; otherwise the larger of 1.5 x the crossing
    and the fits' disagreement (synthetic heights, one unseen patch)."""
    from host.hull_underside import UndersideClosure, _silhouette_doubt

    bottom = np.zeros((8, 8))
    unseen = np.zeros((8, 8), bool)
    unseen[2:6, 2:6] = True
    fitted = np.column_stack([np.zeros(50), np.zeros(50), np.linspace(0.010, 0.030, 50)])

    def doubt(closure_height: float, fits_doubt: float, rms: float) -> UndersideClosure:
        report = UndersideClosure(True, doubt_m=fits_doubt, fit_rms_m=rms)
        _silhouette_doubt(report, fitted, bottom, np.where(unseen, closure_height, np.nan), unseen)
        return report

    short = doubt(0.0007, 0.0004, 0.0003)  # 0.7 mm short of the planes: too shallow
    assert short.overreach_m == pytest.approx(-0.0007) and short.doubt_m == pytest.approx(0.00105)
    assert "too shallow" in short.doubt_reason and short.fits_doubt_m == pytest.approx(0.0004)
    assert doubt(0.0007, 0.002, 0.0003).doubt_m == pytest.approx(0.002)  # the fits' larger: theirs
    # meets the planes: the fits count as well, since each was lowered to the planes as the closure was
    # (they used to give way to the planes' 0.15 mm, as fits left short of them disagreed by that)
    met = doubt(0.0001, 0.002, 0.0003)
    assert met.doubt_m == pytest.approx(0.002) and met.doubt_reason == ""
    assert doubt(0.0001, 0.0001, 0.0003).doubt_m == pytest.approx(0.00015)
    lowered = UndersideClosure(True, doubt_m=0.0004, fit_rms_m=0.0003, touch_shift_m=0.0012)
    _silhouette_doubt(lowered, fitted, bottom, np.where(unseen, 0.0, np.nan), unseen)
    assert lowered.doubt_m == pytest.approx(0.0012) and "lowered 1.20 mm" in lowered.doubt_reason
    # lowered, the fits as fitted keep their say (fresh seed 3509, seen: lowered 0.35 mm, the lowered fits
    # 0.56 mm apart, as fitted 1.26 mm, the bottom 1.9 mm high and the volume -3.06 %)
    short = UndersideClosure(
        True, doubt_m=0.00056, fit_rms_m=0.0005, touch_shift_m=0.00035, short_fits_doubt_m=0.00126
    )
    _silhouette_doubt(short, fitted, bottom, np.where(unseen, 0.0, np.nan), unseen)
    assert (
        short.doubt_m == pytest.approx(0.00126)
        and "as fitted put its lowest point 1.3 mm" in short.doubt_reason
    )
    refuted = doubt(-0.002, 0.0001, 0.0002)  # 2 mm across at 0.2 mm rms
    assert "no ellipsoid's" in refuted.doubt_reason
    assert refuted.below_fit_m == pytest.approx(0.0104, abs=0.2e-3)  # down from the fitted points' lowest
    assert refuted.doubt_m == pytest.approx(refuted.below_fit_m)


def test_the_held_flag_names_what_set_its_doubt():
    from host.turntable import TurntableOptions
    from host.turntable_checks import _check_closure

    held = {"depth_m": 0.003, "doubt_m": 0.002, "resting": False}
    by_fits, by_planes = [], []
    _check_closure(held, TurntableOptions(), by_fits)
    _check_closure(
        {**held, "doubt_reason": "the closed bottom meets the silhouettes' planes"},
        TurntableOptions(),
        by_planes,
    )
    assert "between two fits" in by_fits[0] and "silhouettes' planes" not in by_fits[0]
    assert "silhouettes' planes" in by_planes[0] and "between two fits" not in by_planes[0]


def test_a_closure_short_of_every_plane_is_lowered_to_meet_them():
    """The object touches every lowest silhouette's tangent plane: a closure that stays inside all of
    them is too shallow (held tuning seeds 3402 / 3436: 0.34 / 0.51 mm short, bottom 1.3 / 1.8 mm
    high), one that crosses them is left to the crossing's doubt."""
    from host.hull_underside_evidence import touch_silhouettes

    bottom = np.zeros((8, 8))
    unseen = np.zeros((8, 8), bool)
    unseen[2:6, 2:6] = True
    short = np.where(unseen, 0.0007, np.nan)
    short[2, 2] = 0.0009
    lowered, shift = touch_silhouettes(short, bottom, unseen)
    assert shift == pytest.approx(0.0007) and silhouette_overreach(lowered, bottom, unseen) == pytest.approx(
        0.0
    )
    assert lowered[2, 2] == pytest.approx(0.0002) and np.isnan(lowered[0, 0])
    crossing = np.where(unseen, -0.001, np.nan)
    kept, shift = touch_silhouettes(crossing, bottom, unseen)
    assert shift == 0.0 and np.array_equal(kept, crossing, equal_nan=True)
