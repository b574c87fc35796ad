"""The doubt of a held object's closed underside (host.hull_underside): a bottom that is no ellipsoid's
(here an ellipsoid cut flat well above its lowest point, as a tuber with a flattened belly) cannot be
closed by the ellipsoid of the seen lower half; it must then be closed close to its true bottom or
carry a doubt the pipeline flags (tuning seed 3018: thickness +3.7 mm with a doubt of 0.9 mm, now 2.6 mm:
its bottom deviates where the views see it, and the fits disagree). A flat bottom inside the cap no
view sees, 10 mm above the ellipsoid's lowest point, leaves the seen lower half an exact ellipsoid
(every fit agrees, 0.07 mm) but not the silhouettes: the lowest silhouette rays graze its rim, and the
ellipsoid crosses their tangent planes by 0.87 mm (p95, 9 times its 0.09 mm rms; the whole ellipsoid:
0.05 mm), so the closure's doubt becomes its whole extrapolation below the fitted points and the
pipeline flags it (this was a strict xfail: closed 9.9 mm too deep, unflagged). A flat bottom below the
silhouettes' contact curve changes no view at all and stays a limit of the ellipsoid prior
(tests/host/test_hull_underside_silhouettes.py). The pin under a held tuber is no way out: a point of
the pin is seen by a view exactly when that view's ray to it misses the tuber, i.e. when the point lies
outside the hull, so the highest the pin is seen in any view is the hull's own bottom at the pin, never
its entry into the flesh (exact masks, true poses, held seeds 3007 and 3001: pin seen up to 7.55 /
14.53 mm, the hull's bottom there 7.99 / 14.79 mm, the true bottom 17.82 / 16.83 mm)."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from host.dense import visual_hull
from host.hull_underside import close_unseen_underside
from host.turntable import TurntableOptions
from tests.host.test_hull_underside import HEIGHT, MATRIX, WIDTH, _ring


def _cut_ellipsoid_masks(poses, centre, semi_axes, cut_z: float) -> dict[str, np.ndarray]:
    """Exact silhouettes of an axis-aligned ellipsoid cut off below ``cut_z``: a ray sees it when its
    chord through the ellipsoid reaches above the cut (height is linear along the chord)."""
    shape = np.diag(1.0 / np.asarray(semi_axes) ** 2)
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ np.linalg.inv(MATRIX).T
    masks = {}
    for name, pose in poses.items():
        rays = pixels @ pose[:3, :3]
        eye = -pose[:3, :3].T @ pose[:3, 3]
        origin = eye - centre
        a = np.einsum("ij,jk,ik->i", rays, shape, rays)
        b = 2 * rays @ (shape @ origin)
        c = origin @ shape @ origin - 1.0
        disc = b * b - 4 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        highest = np.maximum(*(eye[2] + rays[:, 2] * (-b + s * root) / (2 * a) for s in (-1, 1)))
        masks[name] = ((disc >= 0) & (highest > cut_z)).reshape(HEIGHT, WIDTH)
    return masks


@functools.lru_cache(maxsize=2)  # shared with tests/host/test_hull_underside_silhouettes.py
def flat_bottom_hull(cut_fraction: float, elevation_deg: float = 30.0):
    """(hull, poses, cut height) of the axis-aligned ellipsoid held 25 mm up, cut flat
    ``cut_fraction`` of its half-thickness below its centre (exact silhouettes)."""
    semi_axes, lift = (0.045, 0.030, 0.025), 0.025
    centre = np.array([0.0, 0.0, lift + semi_axes[2]])
    cut_z = centre[2] - cut_fraction * semi_axes[2]
    poses = _ring(elevation_deg, centre)
    masks = _cut_ellipsoid_masks(poses, centre, semi_axes, cut_z)
    hull = visual_hull(
        masks, poses, MATRIX, (centre - 0.06, centre + 0.06), 0.001, floor_plane=(np.array([0, 0, 1.0]), 0.0)
    )
    return hull, poses, cut_z


def test_a_flat_bottom_is_closed_near_it_or_flagged():
    hull, poses, cut_z = flat_bottom_hull(0.6)  # 10 mm above the ellipsoid's lowest point
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0)
    assert report.closed and not report.resting, report.reason
    error = abs(float(closed.vertices[:, 2].min()) - cut_z)
    limit = TurntableOptions().max_underside_closure_doubt_m
    assert error < 1.5e-3 or report.doubt_m > limit, (error, report.doubt_m)
    assert math.isfinite(report.depth_m) and report.depth_m > 0
    # what flags it is the silhouettes, not the fits (which agree): the reason names the unseen bottom
    assert (
        report.overreach_m > 0.5e-3
        and "crosses the silhouettes under the unseen bottom" in report.doubt_reason
    )
    assert report.doubt_m == pytest.approx(report.below_fit_m) and report.doubt_m > 5 * limit
    summary = report.summary()
    assert summary["doubt_reason"] == report.doubt_reason and summary["overreach_m"] > 0.5e-3
