"""The floor plane is not biased by its own depth noise, and a missed stem makes its neighbours' traits
untrusted (they may hold the missed plant's points)."""

from __future__ import annotations

import numpy as np

from host.mapping import fusion
from host.mapping.plants import PlantResult, _flag_gaps


def test_the_floor_sits_in_the_middle_of_its_noise():
    rng = np.random.default_rng(3)
    floor = np.column_stack([rng.uniform(-3, 3, (60_000, 2)), rng.normal(0.0, 0.006, 60_000)])
    plants = np.column_stack(
        [rng.uniform(-3, 3, 20_000), rng.uniform(-0.2, 0.2, 20_000), rng.uniform(0, 1, 20_000)]
    )
    t, record = fusion.gravity_frame(np.concatenate([floor, plants]), np.array([0, 0, 1.0]), rng)
    assert "floor_tilt_from_imu_deg" in record
    assert abs(t[2, 3]) < 0.0015  # the lowest-12 % subset alone put it 9 mm low here


def test_a_wide_gap_between_stems_flags_its_neighbours():
    xs = [0.0, 0.5, 0.98, 1.95, 2.45, 2.93]  # one stem missed near x = 1.45
    plants = [PlantResult(i, np.array([x, 0.0]), 1000) for i, x in enumerate(xs)]
    _flag_gaps(plants)
    assert [p.trustworthy for p in plants] == [True, True, False, False, True, True]
    assert "missed" in plants[2].reasons[0]
