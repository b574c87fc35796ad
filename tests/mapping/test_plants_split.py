"""Per-plant segmentation's own evidence: a stem found far too close to the next one (a false stem: a low
leaf or fruit in the stem band) and canopy going on past the last stem (a plant whose stem was missed)
flag the plants whose points they displaced; a regular row flags none."""

from __future__ import annotations

import numpy as np

from host.mapping.plants import measure_plants


def _plant(rng, x: float, n: int = 1500) -> np.ndarray:
    """A stem column and an ellipsoidal canopy round it (row frame, metres)."""
    stem = np.column_stack(
        [x + rng.normal(0, 0.003, 200), rng.normal(0, 0.003, 200), rng.uniform(0.02, 0.9, 200)]
    )
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    canopy = np.array([x, 0.0, 0.55]) + u * [0.2, 0.15, 0.3] * rng.uniform(0.6, 1.0, (n, 1))
    return np.concatenate([stem, canopy])


def _row(rng, xs) -> np.ndarray:
    return np.concatenate([_plant(rng, x) for x in xs])


XS = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]
X_RANGE = (-1.5, 4.0)


def test_a_regular_row_flags_no_plant():
    rng = np.random.default_rng(2)
    plants = measure_plants(_row(rng, XS), [np.array([x, 0.0]) for x in XS], X_RANGE)
    assert all(p.trustworthy for p in plants), [p.reasons for p in plants]


def test_a_false_stem_flags_the_plants_it_took_points_from():
    rng = np.random.default_rng(3)
    stems = [np.array([x, 0.0]) for x in sorted([*XS, 1.2])]  # 1.2: a low leaf taken for a stem
    plants = measure_plants(_row(rng, XS), stems, X_RANGE)
    flagged = {round(float(p.stem_xy[0]), 2) for p in plants if not p.trustworthy}
    assert {1.0, 1.2, 1.5} <= flagged and 0.0 not in flagged and 2.5 not in flagged
    assert any("probably false" in r for p in plants for r in p.reasons)


def test_canopy_past_the_last_stem_flags_the_end_plant():
    rng = np.random.default_rng(4)
    pts = _row(rng, [*XS, 3.0])
    pts = pts[~((np.abs(pts[:, 0] - 3.0) < 0.02) & (pts[:, 2] < 0.3))]  # the last plant's stem not seen
    plants = measure_plants(pts, [np.array([x, 0.0]) for x in XS], X_RANGE)
    last = plants[-1]
    assert not last.trustworthy and "canopy goes on" in last.reasons[-1]
    assert all(p.trustworthy for p in plants[:-1])
