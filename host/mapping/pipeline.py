"""The mapping pipeline as plain steps: track -> close loops -> optimise -> integrate -> row frame ->
filter -> OctoMap -> plants -> fruit -> (truth) -> products, each timed, with the checks that decide
``trustworthy``."""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog
from tqdm import tqdm

from agent.errors import ReconstructionError
from host.mapping import (
    cross_pass,
    evaluate,
    fruit,
    fruit_depth,
    fruit_misses,
    fusion,
    plants,
    trajectory_checks,
)
from host.mapping.odometry import OdometryOptions, Tracker, close_loops, optimise

log = structlog.get_logger("phenorig.mapping")


@dataclass(frozen=True)
class MappingOptions:
    odometry: OdometryOptions = field(default_factory=OdometryOptions)
    voxel_m: float = 0.005
    integrate_depth_max_m: float = 1.6
    octomap_m: float = 0.01
    row_half_width_m: float = 0.45
    floor_clearance_m: float = 0.025
    max_lost_fraction: float = 0.02
    max_loop_drift_fraction: float = 0.03
    passes: trajectory_checks.PassCheckOptions = field(default_factory=trajectory_checks.PassCheckOptions)
    cross_pass: cross_pass.CrossPassOptions = field(default_factory=cross_pass.CrossPassOptions)
    seed: int = 0


@dataclass
class MappingResult:
    times: np.ndarray
    poses: np.ndarray  # camera -> map
    points: np.ndarray  # filtered dense map, row frame
    colours: np.ndarray
    row_points: np.ndarray
    row_colours: np.ndarray
    plants: list
    fruits: list
    octomap: dict[str, Any]
    summary: dict[str, Any]
    octree: Any = None  # pyoctomap.OcTree of the filtered map


class Timer:
    """Wall seconds per step, and CPU seconds (all threads of the process): on a shared, loaded machine
    the wall clock measures the other users too, the CPU time only this work."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}

    def __call__(self, name: str):
        timer = self

        class _Span:
            def __enter__(self):
                self.t0, self.c0 = time.perf_counter(), time.process_time()

            def __exit__(self, *exc):
                timer.seconds[name] = timer.seconds.get(name, 0.0) + time.perf_counter() - self.t0
                timer.cpu_seconds[name] = timer.cpu_seconds.get(name, 0.0) + time.process_time() - self.c0

        return _Span()


def _track(frames: Iterable, count: int | None, options: MappingOptions, timer: Timer, run: str):
    tracker, metas, fx = None, [], None
    bar = tqdm(frames, total=count, desc="mapping: tracking", unit="frame", leave=False, disable=None)
    for frame in bar:
        frame.check()
        if tracker is None:
            tracker, fx = Tracker(frame, options.odometry), frame.intrinsics.fx
        with timer("odometry"):
            tracker.track(frame)
        metas.append(
            {"ground_truth": frame.meta.get("ground_truth")} if frame.meta.get("ground_truth") else {}
        )
    if tracker is None:
        raise ReconstructionError(f"{run}: no frames to map")
    log.info("tracked", run=run, step="odometry", frames=len(metas), keyframes=len(tracker.traj.keyframes),
             lost=tracker.traj.lost)  # fmt: skip
    return tracker, metas, fx


def _up_in_map(traj, poses: np.ndarray) -> np.ndarray | None:
    g = np.array(traj.gravity_cam)
    ok = np.all(np.isfinite(g), axis=1)
    if ok.sum() < 3:
        return None
    return np.mean(np.einsum("nij,nj->ni", poses[ok, :3, :3], g[ok]), axis=0)


def _checks(traj, n_frames: int, loop: dict, options: MappingOptions, path_m: float) -> list[dict[str, Any]]:
    lost = traj.lost / max(n_frames, 1)
    checks = [
        {"check": "tracking", "passed": lost <= options.max_lost_fraction, "lost_frames": traj.lost,
         "lost_fraction": round(lost, 4), "fallbacks": traj.fallbacks, "limit": options.max_lost_fraction},
    ]  # fmt: skip
    accepted = [r for r in traj.loops if r["accepted"]]
    closes = (
        len(traj.keyframes) > 2
        and np.linalg.norm(traj.keyframes[-1].pose[:3, 3] - traj.keyframes[0].pose[:3, 3])
        < options.odometry.loop_radius_m
    )
    if accepted:
        drift = max(r["drift_m"] for r in accepted)
        frac = drift / max(path_m, 1e-6)
        checks.append({"check": "loop_closure_drift", "passed": frac <= options.max_loop_drift_fraction,
                       "drift_m": drift, "drift_fraction": round(frac, 4), "loops": len(accepted),
                       "limit": options.max_loop_drift_fraction, **loop})  # fmt: skip
    elif closes or traj.loops:
        checks.append({"check": "loop_closure_drift", "passed": False, "loops": 0,
                       "candidates": len(traj.loops), "why": "the path returns but no loop closure was accepted: "
                       "drift is not bounded"})  # fmt: skip
    return checks


@dataclass
class _Map:
    """The map built from the keyframes' poses, in the row frame (see :func:`_build_map`)."""

    poses: np.ndarray
    dense: np.ndarray
    raw_points: int
    to_row: np.ndarray
    row_info: dict[str, Any]
    x_range: tuple
    pts: np.ndarray
    cols: np.ndarray
    row_pts: np.ndarray
    row_cols: np.ndarray
    checks: list[dict[str, Any]]
    rng: np.random.Generator  # where the map's draws left off: the fruit's draws go on from here


def _build_map(traj, K: np.ndarray, options: MappingOptions, timer: Timer, run: str) -> _Map:
    """Integrate the keyframes, find gravity and the row, filter: the dense map and its row frame. Its
    random draws start from ``options.seed`` each time (the map of the same poses is the same map)."""
    rng = np.random.default_rng(options.seed)
    poses = traj.frame_poses()
    with timer("integration"):
        dense, dense_cols, raw_points = fusion.integrate(
            traj.keyframes, K, options.voxel_m, options.integrate_depth_max_m
        )
    if len(dense) < 1000:
        raise ReconstructionError(f"{run}: the map has only {len(dense)} points: nothing to measure")
    checks = []
    with timer("filtering"):
        up = _up_in_map(traj, poses)
        if up is None:
            up = -poses[0, :3, 1]  # no IMU: the first view's image-up
            checks.append({"check": "gravity", "passed": True, "note": "no IMU: up from the first view"})
        grav, floor = fusion.gravity_frame(dense, up, rng)
        checks.append({"check": "floor", "passed": "floor_tilt_from_imu_deg" in floor, **floor})
        g_pts = fusion.apply(grav, dense)
        row_t, row_info = plants.row_frame(fusion.apply(grav, poses[:, :3, 3]), g_pts)
        pts = fusion.apply(row_t, g_pts)
        keep = fusion.statistical_filter(pts, 16, 2.0)
        pts, cols = pts[keep], dense_cols[keep]
        x_range = tuple(row_info["path_along_m"])
        band = plants.pass_through(pts, options.row_half_width_m, x_range, options.floor_clearance_m)
    return _Map(poses, dense, raw_points, row_t @ grav, row_info, x_range, pts, cols, pts[band], cols[band],
                checks, rng)  # fmt: skip


def map_frames(
    frames: Iterable, count: int | None = None, options: MappingOptions | None = None, run: str = "folder",
    truth: dict[str, Any] | None = None,
) -> MappingResult:  # fmt: skip
    """Map an RGB-D(+IMU) sequence; with ``truth`` (the simulator's) also score it."""
    options = options or MappingOptions()
    timer = Timer()
    wall0 = time.perf_counter()
    tracker, metas, fx = _track(frames, count, options, timer, run)
    return map_tracked(tracker, metas, fx, options, run, truth, timer, wall0)


def map_tracked(
    tracker: Tracker, metas: list, fx: float, options: MappingOptions, run: str = "folder",
    truth: dict[str, Any] | None = None, timer: Timer | None = None, wall0: float | None = None,
) -> MappingResult:  # fmt: skip
    """Everything after tracking: loops, graph, map, filtering, plants, fruit. Given the same tracking it
    gives the same result, run after run (every random draw seeded from ``options.seed``, clouds sorted,
    Open3D's reductions on one thread); the tracking itself is not bit-repeatable (docs/mapping.md)."""
    timer = timer or Timer()
    wall0 = time.perf_counter() if wall0 is None else wall0
    traj = tracker.traj
    with timer("loop_closure"):
        optimise(traj)  # odometry + gyro edges first: loop candidates are then found from better poses
        close_loops(tracker, traj)
        loop = (
            optimise(traj) if any(r["accepted"] for r in traj.loops) else {"optimised": True, "loop_edges": 0}
        )
        loop["gyro_bias"] = {**traj.gyro_bias, "rad_s": tracker.gyro_bias.round(6).tolist()}
    times = np.asarray(traj.times)
    m = _build_map(traj, tracker.K, options, timer, run)
    if options.cross_pass.enabled:
        with timer("cross_pass"):
            tie = cross_pass.tie_passes(traj, tracker.K, m.to_row, options.passes, options.cross_pass)
        loop["cross_pass_edges"] = tie.get("edges", 0) if tie["applied"] else 0
        if tie["applied"]:  # the poses moved: the map is built again from them
            m = _build_map(traj, tracker.K, options, timer, run)
        m.checks.append(tie)
    poses, to_row, row_info, x_range, rng = m.poses, m.to_row, m.row_info, m.x_range, m.rng
    pts, cols, row_pts, row_cols, dense, raw_points = (
        m.pts,
        m.cols,
        m.row_pts,
        m.row_cols,
        m.dense,
        m.raw_points,
    )
    path_m = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    checks = _checks(traj, len(metas), loop, options, path_m) + m.checks
    with timer("trajectory_check"):
        checks.append(trajectory_checks.pass_consistency(traj.keyframes, tracker.K, to_row, options.passes))
    with timer("octomap"):
        octree, octo = fusion.octomap_store(pts, options.octomap_m)
    with timer("plants"):
        stems = plants.find_stems(row_pts)
        plant_results = plants.measure_plants(row_pts, stems, x_range)
    with timer("fruit"):
        above = row_pts[:, 2] > 0.02
        path_row = fusion.apply(to_row, poses[:, :3, 3])
        fruits, colour_model = fruit.find_fruit(row_pts[above], row_cols[above], rng, path_row)
        centres = np.array([f.centre for f in fruits]).reshape(-1, 3)
        for f, pid in zip(fruits, plants.assign_fruit(plant_results, centres), strict=True):
            f.plant = pid
    with timer("fruit_depth"):
        colour_model["depth_fit"] = fruit_depth.refine_radii(
            fruits, traj.keyframes, tracker.K, to_row, colour_model, options.integrate_depth_max_m
        )
    wall = time.perf_counter() - wall0
    summary = _summary(run, traj, times, loop, checks, octo, len(dense), raw_points, plant_results, fruits,
                       colour_model, row_info, timer, wall, metas)  # fmt: skip
    result = MappingResult(
        times, poses, pts, cols, row_pts, row_cols, plant_results, fruits, octo, summary, octree
    )
    result.summary["map_to_row"] = to_row.round(6).tolist()
    if truth is not None:
        result.summary["truth"] = score(result, to_row, truth, metas, fx, options.integrate_depth_max_m)
    return result


MAX_AT_BOUND = 0.2  # fruit whose radius sits at 23 or 30 mm: the points did not pin the radius down
MAX_VOLUME_ERROR_PCT = 8.0  # issue 18's goal: a larger expected error is not vouched for


def _fruit_checks(fruits: list, colour_model: dict[str, Any], bad_fruit: int) -> list[dict[str, Any]]:
    """The fruit count's and volumes' own evidence: slivers against fruit, fruit-shaped clusters of fruit-
    coloured points left on no counted fruit (missed fruit, host.mapping.fruit_misses), radii held at a bound
    (volume unresolved)."""
    rejected = int(colour_model.get("rejected_fits", 0))
    support = {"check": "fruit_support", "passed": rejected <= max(3, len(fruits) - bad_fruit),
               "fruit": len(fruits), "rejected_fits": rejected, "not_trustworthy": bad_fruit}  # fmt: skip
    if not support["passed"]:
        support["why"] = "most sphere fits were slivers: the fruit were seen too partially to count"
    missed = colour_model.pop("count_check", None) or fruit_misses.count_check(len(fruits), {}, [])
    at_bound = [f for f in fruits if min(abs(f.radius_m - b) for b in fruit.RADIUS_BOUNDS_M) < 2e-4]
    share = len(at_bound) / max(len(fruits), 1)
    volume = {"check": "fruit_volume", "passed": bool(fruits) and share <= MAX_AT_BOUND,
              "radius_at_bound_fraction": round(share, 3), "limit": MAX_AT_BOUND}  # fmt: skip
    if not volume["passed"]:
        volume["why"] = (f"{100 * share:.0f} % of the fitted radii sit at the 23/30 mm bounds: the map does "
                         "not resolve the radius, volumes are uncertain")  # fmt: skip
    return [support, missed, volume, _volume_precision(colour_model.get("depth_fit") or {})]


def _volume_precision(depth: dict[str, Any]) -> dict[str, Any]:
    """The fruit's radii measured twice (both aisles, depth and outline: host.mapping.fruit_radius) give
    the run's own measure of how well a radius is known; the volume error it implies must be within the
    goal."""
    expected = depth.get("expected_volume_error_bound_pct")  # one SE over the mean: this row's n fruit
    check = {"check": "fruit_volume_precision", "passed": expected is not None and expected <= MAX_VOLUME_ERROR_PCT,
             "limit_pct": MAX_VOLUME_ERROR_PCT, **depth}  # fmt: skip
    if expected is None:
        check["why"] = (f"only {depth.get('fruit_seen_from_both_sides', 0)} fruit seen from both sides: the "
                        "radii's precision is unknown")  # fmt: skip
    elif not check["passed"]:
        check["why"] = (f"one side's radius error {depth.get('depth_side_sd_mm')} mm (depth), "
                        f"{depth.get('outline_side_sd_mm')} mm (outline), the methods differ by "
                        f"{depth.get('depth_minus_outline_mm')} mm, {depth.get('fruit_radii_disagreeing')} fruit's "
                        f"radii disagree: ~{depth.get('expected_volume_error_pct')} % (+ "
                        f"{depth.get('expected_volume_error_se_pct')} % for {depth.get('fruit')} fruit's scatter) "
                        f"volume error expected, over {MAX_VOLUME_ERROR_PCT} %")  # fmt: skip
    return check


def _summary(run, traj, times, loop, checks, octo, n_dense, raw_points, plant_results, fruits, colour_model,
             row_info, timer, wall, metas) -> dict[str, Any]:  # fmt: skip
    duration = float(times[-1] - times[0]) + (float(np.median(np.diff(times))) if len(times) > 1 else 0.0)
    processing = sum(timer.seconds.values())
    dense_bytes = n_dense * fusion.POINT_BYTES
    raw_bytes = raw_points * fusion.POINT_BYTES
    octo = {**octo, "dense_cloud_points": n_dense, "dense_cloud_bytes": dense_bytes,
            "memory_ratio_to_dense": round(octo["memory_bytes"] / max(dense_bytes, 1), 4),
            "raw_keyframe_points": raw_points,
            "memory_ratio_to_raw_keyframes": round(octo["memory_bytes"] / max(raw_bytes, 1), 4)}  # fmt: skip
    bad_fruit = sum(1 for f in fruits if not f.trustworthy)
    checks += _fruit_checks(fruits, colour_model, bad_fruit)
    reasons = [
        f"{c['check']} failed" + (f": {c['why']}" if "why" in c else "") for c in checks if not c["passed"]
    ]
    if not plant_results:
        reasons.append("no plants found along the row")
    return {
        "run": run,
        "frames": len(metas),
        "keyframes": len(traj.keyframes),
        "duration_s": round(duration, 3),
        "trustworthy": not reasons,
        "reasons": reasons,
        "quality": {"checks": checks},
        "loop_closure": {**loop, "candidates": traj.loops},
        "row": row_info,
        "octomap": octo,
        "plants": [p.row() for p in plant_results],
        "plant_count": len(plant_results),
        "fruit_count": len(fruits),
        "fruit_trustworthy_count": len(fruits) - bad_fruit,
        "fruit_volume_cm3": round(sum(f.volume_m3 for f in fruits) * 1e6, 1),
        "colour_model": colour_model,
        "timing_s": {k: round(v, 2) for k, v in timer.seconds.items()}
        | {"reading_frames": round(max(wall - processing, 0.0), 2)},
        "speed": {
            "processing_s": round(processing, 2),
            "sequence_s": round(duration, 2),
            "realtime_ratio": round(duration / max(processing, 1e-9), 3),
            "ms_per_frame": round(1000 * processing / max(len(metas), 1), 1),
        },  # fmt: skip
        "speed_cpu": _cpu_speed(timer, duration),
    }


def _cpu_speed(timer: Timer, duration: float) -> dict[str, Any]:
    """The speed in CPU seconds (see Timer): the figure that does not depend on the machine's load."""
    cpu = sum(timer.cpu_seconds.values())
    return {"cpu_s": round(cpu, 2), "realtime_ratio_cpu": round(duration / max(cpu, 1e-9), 3),
            "cpu_s_by_step": {k: round(v, 2) for k, v in timer.cpu_seconds.items()}}  # fmt: skip


def score(
    result: MappingResult, to_row: np.ndarray, truth: dict[str, Any], metas: list, fx: float,
    depth_max_m: float = 1.6,
) -> dict:  # fmt: skip
    """The simulator's truth against the result (see host.mapping.evaluate)."""
    gts = [m.get("ground_truth") for m in metas]
    if any(g is None or "cam_to_world" not in g for g in gts):
        return {"note": "frames carry no true pose: trajectory and map not scored"}
    ref = np.array([g["cam_to_world"] for g in gts], float)
    traj = evaluate.trajectory_error(result.times, result.poses, ref)
    row_to_world = traj.pop("map_to_world") @ np.linalg.inv(to_row)
    visible = evaluate.visible_fruit(truth, metas, fx, depth_max_m)
    return {
        "trajectory": traj,
        "plants": evaluate.score_plants(result.plants, row_to_world, truth),
        "fruit": evaluate.score_fruit(result.fruits, row_to_world, truth, visible),
    }
