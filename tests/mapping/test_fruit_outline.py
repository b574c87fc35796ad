"""The fruit's colour-outline radius (host.mapping.fruit_outline) on the simulated row at the true poses:
close to the true radius, blind to a pose offset that the depth fit has to model, silent where there is
no fruit; and the combination with the depth radius (host.mapping.fruit_radius) weighing each by the
run's own spreads, flagging fruit whose two radii disagree."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.sim.greenhouse import GreenhouseScene
from host.mapping.frames import greenhouse_true_keyframes
from host.mapping.fruit import Fruit
from host.mapping.fruit_outline import outline_radius
from host.mapping.fruit_radius import combine


@pytest.fixture(scope="module")
def row():
    scene = GreenhouseScene(5, row_length_m=0.6)
    kfs, _ids, K = greenhouse_true_keyframes(scene, 320, 240)
    return scene.truth()["fruits"], kfs, K


def _outlines(truth, kfs, K, to_row=np.eye(4), view_shift=None):
    out = {}
    for f in truth[:12]:  # a dozen fruit: enough for the figures, and the test stays short
        others = [g for g in truth if g["id"] != f["id"]]
        oc = np.array([g["centre_m"] for g in others]).reshape(-1, 3)
        orad = np.array([g["radius_m"] for g in others])
        got = outline_radius(kfs, K, to_row, np.asarray(f["centre_m"]), f["radius_m"], (oc, orad),
                             view_shift=view_shift)  # fmt: skip
        if got is not None:
            out[f["id"]] = got
    return out


def test_outline_radius_is_near_the_truth(row):
    truth, kfs, K = row
    got = _outlines(truth, kfs, K)
    assert len(got) >= 0.5 * min(len(truth), 12)
    err = np.array([1000 * (got[f["id"]]["radius_m"] - f["radius_m"]) for f in truth if f["id"] in got])
    assert np.mean(np.abs(err)) < 0.8 and abs(np.median(err)) < 0.5, err.round(2)
    assert all(g["views"] >= 3 and g["sd_m"] > 0 for g in got.values())


def test_outline_radius_takes_each_pass_offset_and_is_robust_to_what_is_left(row):
    """The map's passes disagree by ~1 cm: the depth fit's pass offset (``view_shift``) puts the centre
    back in each view; the 2-3 mm it may leave are found by re-centring on the outline."""
    truth, kfs, K = row
    base = _outlines(truth, kfs, K)
    shift = np.eye(4)
    shift[:3, 3] = [0.006, -0.005, 0.006]
    left = np.array([0.002, 0.0015, -0.002])
    moved = _outlines(truth, kfs, K, shift, lambda k: shift[:3, 3] + left)
    common = sorted(set(base) & set(moved))
    assert len(common) >= 0.8 * len(base)
    diff = [abs(base[i]["radius_m"] - moved[i]["radius_m"]) * 1000 for i in common]
    assert np.median(diff) < 0.3, np.round(diff, 2)


def test_no_outline_where_there_is_no_fruit(row):
    _truth, kfs, K = row
    assert outline_radius(kfs, K, np.eye(4), np.array([0.3, 0.0, 1.6]), 0.026) is None


def _fruit(r):
    return Fruit(np.zeros(3), r, 200, 0.001, 0.5, [50.0, 0.0, 0.0])


def test_combine_weighs_by_spread_and_carries_the_methods_disagreement():
    rng = np.random.default_rng(3)
    true = rng.uniform(0.023, 0.030, 30)
    depth = list(true - 0.0008 + rng.normal(0, 0.0012, 30))  # biased, loose
    outline = [{"radius_m": float(t + rng.normal(0, 0.0003)), "sd_m": 0.0002, "views": 8,
                "side_m": [float(t + rng.normal(0, 0.0003)), float(t + rng.normal(0, 0.0003))]}
               for t in true]  # fmt: skip
    sides = list(rng.normal(0, 0.0017, 20))
    fruits = [_fruit(0.0265) for _ in true]
    rec = combine(fruits, depth, outline, sides)
    got = np.array([f.radius_m for f in fruits])
    assert np.mean(np.abs(got - true)) < np.mean(np.abs(np.array(depth) - true)) / 2
    assert 0.5 < -rec["depth_minus_outline_mm"] < 1.1 and rec["disagreement_share_mm"] > 0
    assert rec["expected_volume_error_pct"] > 100 * 3 * 0.0002 / 0.0265
    # a fruit whose two radii disagree far beyond their spreads is flagged
    fruits = [_fruit(0.0265) for _ in true]
    depth[4] = true[4] + 0.006
    combine(fruits, depth, outline, sides)
    assert not fruits[4].trustworthy and "disagree" in fruits[4].reasons[0]
    assert sum(not f.trustworthy for f in fruits) <= 3


def test_combine_without_evidence_has_no_expected_error():
    fruits = [_fruit(0.026) for _ in range(3)]
    rec = combine(fruits, [0.026, None, 0.025], [None, None, None], [0.001])
    assert "expected_volume_error_pct" not in rec and rec["outline_fruit"] == 0
