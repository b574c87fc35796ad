"""The fruit volume check (host.mapping.fruit_radius.combine, host.mapping.pipeline._volume_precision) on
synthetic radii: fruit whose depth and outline radii disagree grossly (a neighbour or a leaf in the outline)
carry their own disagreement into the expected error, and the check passes on the expected error plus its
own scatter over the row's fruit, so a row of such fruit is flagged, not vouched for (issue 18f)."""

from __future__ import annotations

import numpy as np
import pytest

from host.mapping.fruit import Fruit
from host.mapping.fruit_radius import combine
from host.mapping.pipeline import MAX_VOLUME_ERROR_PCT, _volume_precision


def _row(seed: int, n: int, gross: int):
    """n fruit measured twice (depth loose and slightly low, outline tight); ``gross`` outlines swallowed a
    neighbour's rim (+4..9 mm). Returns the fruit, the check's record and the true mean volume error (%)."""
    rng = np.random.default_rng(seed)
    true = rng.uniform(0.023, 0.030, n)
    depth = list(true - 0.0005 + rng.normal(0, 0.0009, n))
    outline_r = true + rng.normal(0, 0.0005, n)
    outline_r[:gross] += rng.uniform(0.004, 0.009, gross)
    outline = [{"radius_m": float(r), "sd_m": 0.0003, "views": 8,
                "side_m": [float(t + rng.normal(0, 0.0005)), float(t + rng.normal(0, 0.0005))]}
               for r, t in zip(outline_r, true, strict=True)]  # fmt: skip
    sides = list(rng.normal(0, 0.0009 * np.sqrt(2), n))
    fruits = [Fruit(np.zeros(3), 0.0265, 200, 0.001, 0.5, [50.0, 0.0, 0.0]) for _ in true]
    rec = combine(fruits, depth, outline, sides)
    got = np.array([f.radius_m for f in fruits])
    return fruits, rec, 100 * float(np.mean(np.abs(got**3 - true**3) / true**3))


@pytest.mark.parametrize("seed", [101, 202, 303])
def test_gross_disagreements_raise_the_expected_error_by_their_own_size(seed):
    _f, clean, clean_true = _row(seed, 100, 0)
    fruits, faulty, faulty_true = _row(seed, 100, 10)
    assert faulty["fruit_radii_disagreeing"] >= 7 and sum(not f.trustworthy for f in fruits) >= 7
    # the check sees what the faults did to the row's volumes: its bound covers the true error ...
    assert faulty["expected_volume_error_bound_pct"] >= faulty_true
    assert faulty["expected_volume_error_pct"] - clean["expected_volume_error_pct"] >= 0.5 * (
        faulty_true - clean_true
    )
    # ... without crying wolf on the clean row
    assert clean_true <= clean["expected_volume_error_bound_pct"] <= 2.0 * clean_true + 1.0


def test_the_check_passes_on_the_bound_and_its_scatter_shrinks_with_more_fruit():
    few = _row(7, 12, 0)[1]
    many = _row(7, 120, 0)[1]
    assert few["expected_volume_error_se_pct"] > 2 * many["expected_volume_error_se_pct"] > 0
    assert few["expected_volume_error_bound_pct"] == pytest.approx(
        few["expected_volume_error_pct"] + few["expected_volume_error_se_pct"], abs=0.02
    )
    # a mean just under the goal whose scatter carries it over is not vouched for, and says why
    rec = {**many, "expected_volume_error_pct": MAX_VOLUME_ERROR_PCT - 0.2, "expected_volume_error_se_pct": 0.5,
           "expected_volume_error_bound_pct": MAX_VOLUME_ERROR_PCT + 0.3}  # fmt: skip
    check = _volume_precision(rec)
    assert not check["passed"] and "scatter" in check["why"] and "disagree" in check["why"]
    assert _volume_precision(many)["passed"]
