"""Repeatability: given the same tracking, everything after it (pose graph, TSDF, filters, floor RANSAC,
plants, fruit voting and RANSAC, keyframe-depth and outline radii) gives the same result on a second run:
the RNG is seeded from the run, the TSDF's cloud is sorted, Open3D's reductions run on one thread.

Not covered, because it is not true: Open3D 0.20's tensor RGB-D odometry itself. Given the same images
made anew it returns transforms that differ (1e-8 to 2e-5 m on one level, up to 4 mm on a weakly
constrained pair with three levels; on one thread; docs/mapping.md), so the tracking and the loop
closure's registrations (which make their images anew) are left out here: loop closure is stubbed."""

from __future__ import annotations

import copy

import numpy as np

from agent.drivers.sim.greenhouse import GreenhouseScene
from host.mapping.frames import greenhouse_stream
from host.mapping.pipeline import MappingOptions, _track, map_tracked


def _run(tracker, metas, fx, options, truth):
    again = copy.copy(tracker)
    again.traj = copy.deepcopy(tracker.traj)
    return map_tracked(again, metas, fx, options, "repeat", truth)


def test_two_runs_from_the_same_tracking_give_the_same_map_and_figures(monkeypatch):
    scene = GreenhouseScene(9, row_length_m=0.5, speed_mps=0.8)
    options = MappingOptions(seed=9)
    from host.mapping.pipeline import Timer

    tracker, metas, fx = _track(greenhouse_stream(scene, 8.0, 320, 240), None, options, Timer(), "repeat")
    monkeypatch.setattr("host.mapping.pipeline.close_loops", lambda tracker, traj: None)
    a, b = (_run(tracker, metas, fx, options, scene.truth()) for _ in range(2))
    assert np.array_equal(a.poses, b.poses)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.colours, b.colours)
    assert [(f.centre.tolist(), f.radius_m, f.trustworthy) for f in a.fruits] == [
        (f.centre.tolist(), f.radius_m, f.trustworthy) for f in b.fruits
    ]
    assert a.summary["truth"] == b.summary["truth"] and a.summary["reasons"] == b.summary["reasons"]
    assert len(a.fruits) > 0 and len(a.plants) > 0
