"""A pose-less plant's masks are bounded by its sparse points as a posed plant's are (host.plant_points).

Seed 3201 (pose-less): the two top leaves' points were the highest 2 % in z, the rank trim took them,
the object box stopped 49 mm (metric) under the plant's top and every mask lost both leaves (height
-36 mm, flagged only by the hull's own check)."""

import numpy as np

from host.turntable_masks import TableTop, _object_geometry


def _plant_in_model_units(rng: np.random.Generator) -> np.ndarray:
    """A pose-less model's plant: the table at z = -0.25 (cameras at z = 0), the pot's wall holding
    98 % of the points, the upper leaves the highest 1.5 %."""
    angle, z = rng.uniform(0, 2 * np.pi, 2000), rng.uniform(-0.245, -0.17, 2000)
    pot = np.column_stack([0.05 * np.cos(angle), 0.05 * np.sin(angle), z])
    leaves = np.column_stack(
        [rng.normal(0, 0.01, 30), rng.normal(0, 0.01, 30), np.linspace(-0.12, -0.03, 30)]
    )
    return np.vstack([pot, leaves])


def test_a_poseless_plants_few_high_points_reach_its_object_box():
    points = _plant_in_model_units(np.random.default_rng(5))
    table = TableTop(-0.25, 0.12, 1.0, bounds=True, margin=0.012)
    _, box, _ = _object_geometry(points, table, posed=False, plant=True)
    assert box[1][2] > points[:, 2].max(), (box[1][2], points[:, 2].max())


def test_a_poseless_tubers_box_keeps_the_rank_trim():
    """Compact objects keep the central 96 %: a stray point high above does not stretch their box."""
    rng = np.random.default_rng(6)
    points = np.column_stack(
        [rng.normal(0, 0.02, 800), rng.normal(0, 0.02, 800), rng.uniform(-0.24, -0.2, 800)]
    )
    points = np.vstack([points, [[0.0, 0.0, -0.02]] * 5])
    table = TableTop(-0.25, 0.12, 1.0, bounds=True, margin=0.012)
    _, box, _ = _object_geometry(points, table, posed=False, plant=False)
    assert box[1][2] < -0.1
