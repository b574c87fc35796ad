"""Conveyor RGB-D bench: count, volume, registration and speed on a randomised simulated belt.

    PYTHONPATH=. python bench/conveyor_bench.py [--seed 7001] [--tubers 50] [--width 848] [--register 30]
        [--profile N]

One belt of ``--tubers`` randomised tubers (touching neighbours, soil, push-pins on 80 %, D405-like depth
noise) runs under the camera at 30 fps; the conveyor pipeline processes the stream as it is rendered
(only its own time is counted). Printed:

- count: every tuber once (tracks matched to the simulator's ids; duplicates, misses, extras);
- volume: RMSE (ml) and relative error of the central-symmetry completion against the exact volume,
  all tubers and trustworthy ones;
- registration: ``--register`` fused partial clouds with a pin registered onto their complete twins
  (sampled from the exact shape with its skin, moved by a random rigid transform): RMSE, one-way
  Chamfer, rotation error, share of wrong rotation choices (> 10 deg off), how many are off by > 2 deg and
  how many of those are still marked trustworthy (goal 0); plus a few without a pin (global
  registration, flagged). The partial clouds are in the belt frame, so the belt contact is used;
- speed: the pipeline's time against the stream's duration (ratio to real time at 30 fps, by wall time
  and by CPU time: on a shared machine the wall time counts other programs too), where the time goes
  (and the normal-direction averaging's share of the measuring), and the baseline of the same run
  (height maps alone, the least any depth pipeline does); with ``--profile N`` the N functions of the
  pipeline with the most own time (cProfile).
The seed defaults to one never used while writing the pipeline.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.drivers.sim.conveyor import ConveyorScene, twin_cloud  # noqa: E402
from host.conveyor.pipeline import ConveyorRun  # noqa: E402
from host.conveyor.simstream import attach_truth, belt_stream  # noqa: E402
from host.registration import RegistrationOptions, register, rotation_error_deg  # noqa: E402

DENOISE_S = [0.0]  # time inside the normal-direction averaging (host.conveyor.measure.surface_mean)


def _time_denoising() -> None:
    """Count the time of the measuring step's normal-direction averaging (for the breakdown)."""
    import host.conveyor.measure as measure

    inner = measure.surface_mean

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            DENOISE_S[0] += time.perf_counter() - t0

    measure.surface_mean = timed


def run_belt(scene, width, height, profiler=None):
    run = ConveyorRun()
    metas, proc, base, frames = {}, 0.0, 0.0, 0
    cpu = 0.0
    for f in belt_stream(scene, width=width, height=height):
        metas[f.index] = {"ground_truth": f.meta["ground_truth"], "camera_pose": f.meta["camera_pose"]}
        t0, c0 = time.perf_counter(), time.process_time()
        _profiled(profiler, run.add, f)
        proc += time.perf_counter() - t0
        cpu += time.process_time() - c0
        if run.belt is not None:
            t0 = time.perf_counter()
            run.belt.height_map(f.depth_mm, f.intrinsics, run._rays)
            base += time.perf_counter() - t0
        frames += 1
    t0, c0 = time.perf_counter(), time.process_time()
    result = _profiled(profiler, run.finish)
    proc += time.perf_counter() - t0
    cpu += time.process_time() - c0
    attach_truth(metas, result.tubers, result.belt)
    result.timings_s["cpu_s"] = cpu
    return result, metas, proc, base, frames


def _profiled(profiler, call, *args):
    """``call(*args)``, counted by ``profiler`` if there is one (only the pipeline, never the renderer)."""
    if profiler is None:
        return call(*args)
    profiler.enable()
    try:
        return call(*args)
    finally:
        profiler.disable()


def profile_report(profiler, top: int) -> None:
    """The pipeline's functions by their own time (cProfile), the costliest ``top``."""
    import io
    import pstats

    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(top)
    lines = [x for x in out.getvalue().splitlines() if x.strip()]
    start = next((k for k, x in enumerate(lines) if x.lstrip().startswith("ncalls")), 0)
    print("   profile (own time per function, pipeline only):")
    for line in lines[start:]:
        print("     " + line)


def count_report(scene, result) -> None:
    ids = [t.truth["id"] for t in result.tubers if t.truth]
    unmatched = sum(1 for t in result.tubers if not t.truth)
    dup = len(ids) - len(set(ids))
    missed = sorted(set(range(len(scene.tubers))) - set(ids))
    touching = sum(1 for t in result.tubers if t.quality.get("touching_neighbour", {}).get("value"))
    print(
        f"count: {len(result.tubers)} tracks for {len(scene.tubers)} tubers ({touching} split from touching "
        f"groups): duplicates {dup}, missed {len(missed)} {missed[:10]}, unmatched tracks {unmatched}, "
        f"short tracks ignored {result.short_tracks} -> every tuber once: {dup == 0 and not missed and not unmatched}"
    )


def volume_report(result) -> None:
    rows = [
        (t.traits["volume_ml"], t.truth["volume_m3"] * 1e6, t.trustworthy)
        for t in result.tubers
        if t.truth and t.traits.get("volume_ml")
    ]
    for label, sel in (("all", rows), ("trustworthy", [r for r in rows if r[2]])):
        if not sel:
            print(f"volume ({label}): none")
            continue
        m, tr = np.array([r[0] for r in sel]), np.array([r[1] for r in sel])
        rel = (m - tr) / tr
        print(
            f"volume ({label}, n={len(sel)}): RMSE {math.sqrt(np.mean((m - tr) ** 2)):.1f} ml, mean error "
            f"{np.mean(m - tr):+.1f} ml, relative error mean {np.mean(rel) * 100:+.1f} % / mean |.| "
            f"{np.mean(np.abs(rel)) * 100:.1f} % / max |.| {np.max(np.abs(rel)) * 100:.1f} %  (truth "
            f"{tr.min():.0f}..{tr.max():.0f} ml; target RMSE <= 15 ml)"
        )
    flagged = [t for t in result.tubers if not t.trustworthy]
    reasons = {}
    for t in flagged:
        for r in t.reasons:
            key = r.split(" = ")[0]
            reasons[key] = reasons.get(key, 0) + 1
    print(f"flagged: {len(flagged)} of {len(result.tubers)}, reasons {reasons}")


def true_transform(result_tuber, metas, belt) -> np.ndarray:
    meta = metas[result_tuber.reference.frame]
    w2c = np.asarray(meta["camera_pose"]["world_to_cam"])
    l2w = np.asarray(result_tuber.truth["local_to_world"])
    return np.linalg.inv(l2w) @ np.linalg.inv(w2c) @ np.linalg.inv(belt.cam_to_belt())


def registration_report(scene, result, metas, n: int, rng) -> None:
    from scipy.spatial.transform import Rotation

    stats = {True: [], False: []}
    for t in result.tubers:
        if not t.truth or len(t.points) < 500:
            continue
        with_pin = t.truth["pin"] is not None
        want = n if with_pin else max(3, n // 6)
        if len(stats[with_pin]) >= want:
            continue
        bt = scene.tubers[t.truth["id"]]
        local, colours = twin_cloud(bt, 150_000, rng)
        g = np.eye(4)
        g[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        g[:3, 3] = rng.uniform(-0.2, 0.2, 3)
        twin = local @ g[:3, :3].T + g[:3, 3]
        truth = g @ true_transform(t, metas, result.belt)
        t0 = time.perf_counter()
        reg = register(t.points, t.colors, twin, colours, RegistrationOptions(belt_frame=True))
        stats[with_pin].append(
            (
                reg.rmse_m * 1000,
                reg.chamfer_m * 1000,
                rotation_error_deg(reg.transform, truth),
                np.linalg.norm(reg.transform[:3, 3] - truth[:3, 3]) * 1000,
                reg.trustworthy,
                reg.pin_used,
                time.perf_counter() - t0,
                [r.split(" = ")[0] for r in reg.reasons],
                reg.quality.get("rotation_stable", {})
                .get("value", {})
                .get("largest_deviation_deg", math.nan),
            )
        )
    for with_pin, label in ((True, "with pin"), (False, "without pin (global, flagged)")):
        s = stats[with_pin]
        if not s:
            print(f"registration {label}: none")
            continue
        a = np.array([x[:4] for x in s])
        a[~np.isfinite(a)] = np.nan
        wrong = np.mean(a[:, 2] > 10)
        trusted_wrong = sum(1 for x, row in zip(s, a, strict=True) if x[4] and row[2] > 10)
        over2 = int(np.sum(a[:, 2] > 2))
        trusted_over2 = sum(1 for x, row in zip(s, a, strict=True) if x[4] and row[2] > 2)
        reasons = {}
        for x in s:
            for r in x[7]:
                reasons[r] = reasons.get(r, 0) + 1
        print(
            f"registration {label} (n={len(s)}): RMSE median {np.nanmedian(a[:, 0]):.3f} mm (p90 "
            f"{np.nanpercentile(a[:, 0], 90):.3f}), one-way Chamfer median {np.nanmedian(a[:, 1]):.3f} mm, rotation "
            f"error median {np.median(a[:, 2]):.2f} deg (p90 {np.nanpercentile(a[:, 2], 90):.2f}), translation "
            f"median {np.median(a[:, 3]):.2f} mm; wrong rotation chosen {wrong * 100:.0f} %; pin found in both "
            f"{sum(x[5] for x in s)}/{len(s)}; trustworthy {sum(x[4] for x in s)}/{len(s)}; "
            f"{np.mean([x[6] for x in s]):.1f} s each"
        )
        print(
            f"   wrong and marked trustworthy: {trusted_wrong} (must be 0); rotation error > 2 deg: {over2}, of "
            f"them trustworthy {trusted_over2} (goal 0: <= 2 deg or flagged); flag reasons {reasons}; rotation "
            f"deviation with an eighth of the view left out median {np.nanmedian([x[8] for x in s]):.2f} deg, error median "
            f"{np.median(a[:, 2]):.2f} deg"
        )
        if with_pin:
            print(
                "   targets: RMSE <= 0.5 mm median, rotation <= 2 deg (published: 0.59 +- 0.11 mm, Chamfer 1.04)"
            )


def speed_report(result, proc, base, frames) -> None:
    timings = dict(result.timings_s)
    cpu = timings.pop("cpu_s", None)
    duration = frames / 30.0
    print(
        f"speed: {frames} frames = {duration:.1f} s of belt at 30 fps processed in {proc:.1f} s -> "
        f"{duration / proc:.2f}x real time ({proc / frames * 1000:.0f} ms/frame; budget 33 ms)"
        + (
            ""
            if cpu is None
            else f"; CPU time {cpu:.1f} s (all threads) -> {duration / cpu:.2f}x real time by CPU time (the wall "
            "time counts other programs' load too)"
        )
    )
    total = sum(timings.values())
    parts = ", ".join(f"{k} {v:.1f} s ({v / total * 100:.0f} %)" for k, v in timings.items())
    print(f"   where the time goes: {parts}")
    if timings.get("measure"):
        print(
            f"   of the measuring: normal-direction averaging {DENOISE_S[0]:.1f} s "
            f"({DENOISE_S[0] / timings['measure'] * 100:.0f} %)"
        )
    print(
        f"   baseline of this run (height map per frame only): {base / frames * 1000:.1f} ms/frame; the pipeline "
        f"is {proc / max(base, 1e-9):.0f}x the baseline"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=7001)
    ap.add_argument("--tubers", type=int, default=50)
    ap.add_argument("--width", type=int, default=848)
    ap.add_argument("--register", type=int, default=30)
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="print the N costliest functions")
    args = ap.parse_args(argv)
    _time_denoising()
    height = round(args.width * 9 / 16)
    scene = ConveyorScene(args.seed, n_tubers=args.tubers, touching_fraction=0.3, pin_fraction=0.8)
    print(
        f"belt: seed {args.seed}, {args.tubers} tubers, {args.width}x{height} D405 view at 30 fps, "
        f"{scene.speed} m/s, {scene.duration_s():.1f} s"
    )
    t0 = time.perf_counter()
    profiler = None
    if args.profile > 0:
        import cProfile

        profiler = cProfile.Profile()
    result, metas, proc, base, frames = run_belt(scene, args.width, height, profiler)
    print(
        f"(rendering + processing took {time.perf_counter() - t0:.0f} s; belt speed estimated "
        f"{result.speed_mps:.4f} m/s, true {scene.speed})"
    )
    count_report(scene, result)
    volume_report(result)
    speed_report(result, proc, base, frames)
    if profiler is not None:
        profile_report(profiler, args.profile)
    registration_report(scene, result, metas, args.register, np.random.default_rng(args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
