"""``trajectory_passes`` measures the passes' disagreement, not the stem finder's mistakes: a low fruit or a
leaf tip in the stem band is no stem, two different things taken for one stem are left out of the figure
(counted as mismatches), and a heading drift integrated along the true path is caught while a tiny one
passes."""

from __future__ import annotations

import numpy as np

from host.mapping import evaluate
from host.mapping.trajectory_checks import (
    PassCheckOptions,
    _offset_verdict,
    pass_consistency,
    pass_stems,
    smooth_inliers,
    with_heading_drift,
)
from tests.mapping.test_odometry_passes import row_keyframes  # noqa: F401  (the rendered row's fixture)


def _band(rng, stems_x, balls=()):
    """Band points (row frame): vertical stems of 6 mm radius through 4-16 cm, and 5 cm balls."""
    parts = []
    for x in stems_x:
        z = rng.uniform(0.04, 0.16, 300)
        a = rng.uniform(-np.pi / 2, np.pi / 2, 300)  # the half facing one aisle
        parts.append(np.column_stack([x + 0.006 * np.sin(a), -0.006 * np.cos(a), z]))
    for c in balls:
        u = rng.normal(size=(900, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        p = np.asarray(c) + 0.025 * u
        parts.append(p[(p[:, 2] > 0.04) & (p[:, 2] < 0.16)])
    return np.concatenate(parts)


def test_a_low_fruit_in_the_band_is_no_stem():
    rng = np.random.default_rng(1)
    stems_x = [0.0, 0.5, 1.0, 1.5]
    # a low fruit between two stems, one hanging 5 cm beside its stem (the density peak moves onto it)
    pts = _band(rng, stems_x, balls=[(0.75, 0.0, 0.06), (1.05, 0.02, 0.14), (1.05, 0.02, 0.09)])
    found = pass_stems(pts, PassCheckOptions())
    assert len(found) == 4, found
    assert np.allclose(sorted(s[0] for s in found), stems_x, atol=0.01)


def test_mismatched_stems_are_left_out_of_the_figure():
    """12 stems whose offsets follow a smooth drift (3 mm along, 5-15 mm across) and two that are
    different things 6-8 cm apart: the figure is the smooth part's, the two are counted."""
    x = np.linspace(-3, 3, 12)
    d = np.column_stack([np.full(12, 0.003), -0.005 - 0.01 * (x + 3) / 6])
    d[4] = [0.065, -0.05]
    d[9] = [-0.055, 0.03]
    assert list(np.flatnonzero(~smooth_inliers(x, d, 0.015))) == [4, 9]
    pairs = [(np.array([xi, 0.0]) + di, np.array([xi, 0.0])) for xi, di in zip(x, d, strict=True)]
    out = _offset_verdict(pairs, PassCheckOptions())
    smooth = np.delete(d, [4, 9], axis=0)
    assert out["passed"] and out["mismatched_stems"] == 2
    assert abs(out["half_offset_m"] - np.sqrt(np.mean(np.sum(smooth**2, axis=1))) / 2) < 1e-4
    assert out["half_offset_all_m"] > 2 * out["half_offset_m"]
    many = d.copy()
    many[[1, 6, 11]] = [[0.07, 0.0], [-0.06, 0.04], [0.05, -0.07]]  # 5 of 12 off: no verdict
    bad = _offset_verdict([(np.array([xi, 0.0]) + di, np.array([xi, 0.0])) for xi, di in zip(x, many, strict=True)],
                          PassCheckOptions())  # fmt: skip
    assert not bad["passed"] and "unevenly" in bad["why"]


def test_a_drifting_trajectory_fails_and_a_tiny_drift_passes(row_keyframes):  # noqa: F811
    _scene, K, kfs = row_keyframes
    truth = np.array([k.pose for k in kfs])
    times = np.array([k.t_s for k in kfs])
    verdicts = {}
    for rate in (0.005, 0.12):
        moved = with_heading_drift(kfs, rate)
        rmse = evaluate.trajectory_error(times, np.array([k.pose for k in moved]), truth)["rmse_m"]
        verdicts[rate] = (rmse, pass_consistency(moved, K, np.eye(4)))
    small, large = verdicts[0.005], verdicts[0.12]
    assert small[0] < 0.01 and small[1]["passed"], small
    assert large[0] > 0.05 and not large[1]["passed"], large
    assert large[1]["half_offset_m"] > 0.02 and large[1]["mismatched_stems"] <= 1
