"""Registration of a partial view onto its twin: pin-guided with automatic rotation choice, and
geometric (no pin) flagged as less certain."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agent.drivers.sim.conveyor import ConveyorScene, twin_cloud
from agent.errors import ReconstructionError
from host.registration import find_pin, register, rotation_error_deg


def _partial_and_twin(seed: int, pin: bool):
    """The twin (complete, own frame, moved by a random rigid G) and a partial view from above of the
    tuber at rest (its upper surface with 0.3 mm noise), as a fused belt cloud would be."""
    scene = ConveyorScene(seed, n_tubers=1, pin_fraction=1.0 if pin else 0.0)
    tuber = scene.tubers[0]
    rng = np.random.default_rng(seed)
    local, colours = twin_cloud(tuber, 60000, rng)
    world = local @ tuber.rest[:3, :3].T + tuber.rest[:3, 3]
    # seen from 0.33 m above: keep points nearer the camera than the surface behind them (top part)
    up = world[:, 2] > np.percentile(world[:, 2], 45)
    partial = world[up][::3]
    partial = partial + rng.normal(0, 0.0003, partial.shape)
    g = np.eye(4)
    g[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    g[:3, 3] = rng.uniform(-0.1, 0.1, 3)
    twin = local @ g[:3, :3].T + g[:3, 3]
    truth = g @ np.linalg.inv(tuber.rest)
    return partial, colours[up][::3], twin, colours, truth


def test_pin_guided_registration_picks_the_right_rotation():
    partial, pc, twin, tc, truth = _partial_and_twin(71, pin=True)
    assert find_pin(partial, pc) is not None and find_pin(twin, tc) is not None
    result = register(partial, pc, twin, tc)
    assert result.pin_used and result.certainty == "high"
    assert rotation_error_deg(result.transform, truth) < 2.0
    assert np.linalg.norm(result.transform[:3, 3] - truth[:3, 3]) < 0.002
    assert result.rmse_m < 0.0006 and result.chamfer_m < 0.0006 and result.trustworthy
    assert sum(c["name"].startswith("pin") for c in result.candidates) == 36
    assert result.to_dict()["transform"][3] == [0, 0, 0, 1]
    assert result.quality["pin_agreement"]["ok"] and result.quality["geometry_agreement"]["ok"]


def test_without_a_pin_global_registration_is_flagged_less_certain():
    partial, pc, twin, tc, truth = _partial_and_twin(72, pin=False)
    result = register(partial, pc, twin, tc)
    assert not result.pin_used and result.certainty == "low" and not result.trustworthy
    assert not result.quality["pin"]["ok"]


def test_bad_clouds_are_refused():
    pts = np.zeros((10, 3))
    with pytest.raises(ReconstructionError, match="partial cloud"):
        register(pts, np.zeros((10, 3), np.uint8), np.random.rand(500, 3), np.zeros((500, 3), np.uint8))
    bad = np.random.rand(500, 3)
    bad[3, 1] = np.nan
    with pytest.raises(ReconstructionError, match="twin"):
        register(np.random.rand(500, 3), np.zeros((500, 3), np.uint8), bad, np.zeros((500, 3), np.uint8))


def test_belt_contact_tells_the_upper_half_from_the_lower():
    """The twin brought into the belt frame by the right transform stands on the belt under the view; the
    same view matched onto the twin's underside puts the twin through the belt and over bare belt."""
    from host.registration.evidence import belt_evidence

    partial, _, twin, _, truth = _partial_and_twin(74, pin=False)
    right = belt_evidence(partial, twin, truth)
    assert right.below_mm < 1.0 and right.over_bare_belt < 0.05 and right.top_mm < 1.0
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    centre = partial.mean(axis=0)
    flip[:3, 3] = centre - flip[:3, :3] @ centre  # turned over in place: the view now faces the belt
    wrong = belt_evidence(partial, twin, truth @ flip)
    assert wrong.below_mm > 10.0 or wrong.over_bare_belt > 0.3 or wrong.above_seen > 0.3
