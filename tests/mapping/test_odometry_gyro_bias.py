"""The gyro bias refined by the loop closure (host.mapping.odometry.correct_gyro_bias): a loop's gyro
chain carrying a bias error is brought back to the loop's registered rotation, the error is recovered on
the axis the loop observes (heading) and left alone on the axes it does not; no loop, no change."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.mapping.odometry import Trajectory, _log_rotation, _so3_exp, correct_gyro_bias

DT = 0.33  # s between keyframes (0.1 m at 0.3 m/s)


def _loop_graph(bias_error: np.ndarray, n: int = 200, rng_seed: int = 4) -> tuple[Trajectory, list]:
    """A loop of ``n`` keyframes turning once round the camera's vertical (y) axis with a little roll and
    pitch; gyro edges integrated with ``bias_error`` too much; one loop edge (last -> first) exact."""
    rng = np.random.default_rng(rng_seed)
    rate = np.array([0.0, 2 * math.pi / (n * DT), 0.0])
    true = [_so3_exp((rate + rng.normal(0, 0.01, 3)) * DT) for _ in range(n - 1)]
    traj = Trajectory()
    for k, r in enumerate(true, start=1):
        m = np.eye(4)
        m[:3, :3] = r @ _so3_exp(bias_error * DT)
        traj.gyro_dt[len(traj.edges)] = DT
        traj.edges.append((k, k - 1, m, np.eye(6), False))
    chain = np.eye(3)
    for r in true:
        chain = chain @ r
    loop = np.eye(4)
    loop[:3, :3] = chain
    traj.edges.append((n - 1, 0, loop, np.eye(6), True))
    return traj, true


def test_the_loop_recovers_the_heading_bias_and_closes_the_rotation():
    error = np.array([1e-4, 3.5e-4, -1e-4])  # rad/s: 0.02 deg/s on the heading axis, a standstill's error
    traj, true = _loop_graph(error)
    record = correct_gyro_bias(traj)
    assert record["corrected"] and record["loops"] == 1
    before, after = record["loop_rotation_left_deg"]
    assert before == pytest.approx(math.degrees(error[1] * DT * len(true)), rel=0.2)  # ~1.4 deg
    assert after < 0.02
    change = np.array(record["bias_change_rad_s"])
    assert change[1] == pytest.approx(error[1], rel=0.05)
    assert np.all(np.abs(change[[0, 2]]) < 1.5e-4)  # unobserved axes: held near zero by the prior
    # the edges themselves now hold the corrected gyro: each within the unobserved axes' share of the truth
    worst = max(
        np.linalg.norm(_log_rotation(r.T @ traj.edges[k - 1][2][:3, :3])) for k, r in enumerate(true, 1)
    )
    assert worst < 2e-4 * DT


def test_without_a_loop_nothing_changes():
    traj, _true = _loop_graph(np.array([0.0, 3e-4, 0.0]))
    traj.edges.pop()  # no loop closure edge
    before = [e[2].copy() for e in traj.edges]
    record = correct_gyro_bias(traj)
    assert not record["corrected"] and "no loop closure" in record["why"]
    assert all(np.array_equal(a, e[2]) for a, e in zip(before, traj.edges, strict=True))
